# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Decoders side by side
#
# `api.compare` (`rlbmi compare`) runs several decoders on the same trials: the paper's Q-KTD (`qktd`), linear
# Q-learning (`linear`, Watkins's Q(λ)), Q-learning with an MLP value function (`mlp`, after DiGiovanna et al.
# 2009) and the supervised LDA reference (`supervised`: it is told the true targets, so it is **not** a
# reinforcement learner: the data's bound).
#
# On a scenario every decoder runs its own closed loop with the same seed (the same subject and target order;
# the subject co-adapts, so the states differ after trial 1). On a recording every decoder sees the very same
# states, on one projection.

# %%
from app import api

side = api.compare(["qktd", "linear", "mlp", "supervised"], scenario="paper-exp2", seed=3, grid_size=32)
print(side.handling)
side.summary

# %% [markdown]
# The recording: per decoder its Q views and policy with the failures marked (`decoders/<name>/...`), Fig. 2
# overlaid per decoder (`series/...`) and the summary table.

# %%
side.show(height=640)

# %% [markdown]
# Every decoder's per-trial table, a `decoder` column first: success over the session, per decoder.

# %%
trials = side.trials
trials.groupby("decoder", sort=False)["success"].agg(["mean", "sum", "count"])

# %%
import matplotlib.pyplot as plt

fig, ax = plt.subplots(figsize=(6, 3))
for name, rows in trials.groupby("decoder", sort=False):
    ax.plot(rows["trial"], rows["success"].astype(float).rolling(5, min_periods=1).mean(), label=name)
ax.set(xlabel="trial", ylabel="success (last 5)", ylim=(0, 1.05))
ax.legend()
plt.show()

# %% [markdown]
# ## On a recording
#
# The same decoders on one recorded session: every decoder sees the same states in the same order.

# %%
import tempfile
from pathlib import Path

from app.recordings.examples import write_example_nwb

nwb = write_example_nwb(Path(tempfile.mkdtemp(prefix="rlbmi-compare-")) / "session.nwb", n_trials=40)
recorded = api.compare(["qktd", "mlp"], recording=nwb, seed=0, grid_size=32)
recorded.summary[["decoder", "label", "successes", "n_trials", "user_failures", "decoder_failures"]]

# %% [markdown]
# Each decoder's own settings go through `api.run(..., decoder="mlp", hidden_sizes=(32, 16))`; a setting a
# decoder does not have is refused:

# %%
try:
    api.run("paper-exp2", decoder="linear", kernel_size=5.0)
except ValueError as error:
    print(error)
