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
# # Quickstart: the paper's experiment 2
#
# Run the paper's second experiment (a trained subject who co-adapts with the Q-KTD decoder over two targets),
# look at it in the Rerun viewer, and read its per-trial table. `app.api` is the one public module: each of its
# functions is a command (`api.run` is `rlbmi run`), with the same results bit for bit.

# %%
from app import api

result = api.run("paper-exp2", seed=0, grid_size=64)
result.summary

# %% [markdown]
# ## Look
#
# `show()` opens the recording inline (the viewer runs in the page): scrub the `trial` timeline to watch the
# states gather on the projected plane, the Q contour of each action and the policy partition change, the failed
# trials marked, and Fig. 2's success, TD error and Q traces grow below. Outside a notebook it opens the native
# viewer; `result.save("exp2.rrd")` keeps the file.

# %%
result.show(height=640)

# %% [markdown]
# ## Read the table
#
# One row per trial, the columns of `rlbmi run --metrics` (see the site's *Outputs* page): the target, the
# decoded action, the reward, the TD error, the Q value of each action before the update, the decoder's kernel
# size and dictionary size, the simulator's ground truth (`lapse`, never seen by the decoder) and who failed.

# %%
trials = result.trials
trials.head(10)

# %%
print(trials.dtypes.to_string())

# %% [markdown]
# Success per target, and the learning curve: the success rate over a sliding window of 10 trials.

# %%
trials.groupby("target")["success"].mean()

# %%
import matplotlib.pyplot as plt

curve = trials["success"].astype(float).rolling(10, min_periods=1).mean()
fig, ax = plt.subplots(figsize=(6, 2.5))
ax.plot(trials["trial"], curve)
ax.set(xlabel="trial", ylabel="success (last 10)", ylim=(0, 1.05), title="paper-exp2, seed 0")
plt.show()

# %% [markdown]
# The same session from the command line, and its table, are the same numbers:
#
#     rlbmi run --scenario paper-exp2 --seed 0 --grid-size 64 --metrics exp2.csv --save exp2.rrd
#
# Decoder settings are keyword arguments named as the flags (`step_size=0.3` is `--step-size 0.3`); a setting the
# decoder lacks, or a value out of range, is a `ValueError` naming it:

# %%
try:
    api.run("paper-exp2", step_size=3.0)
except ValueError as error:
    print(error)
