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
# # A study and its analysis
#
# `api.study` (`rlbmi study run`) runs sources x a grid of settings x seeds on Ray into one folder: here a small
# one on a local Ray of two workers (two step sizes, three seeds of the paper's experiment 2). On a cluster, give
# `address="HEAD_IP:6379"` (see the site's *Studies on a Ray cluster*).

# %%
import tempfile
from pathlib import Path

from app import api

out = Path(tempfile.mkdtemp(prefix="rlbmi-study-")) / "steps"
spec = {"scenarios": ["paper-exp2"], "seeds": "0-2", "grid": {"step_size": [0.2, 0.8]}}
result = api.study(spec, out=out, workers=2)
result.summary

# %% [markdown]
# The folder holds `study.toml` (the resolved spec), `runs.parquet`, `trials.parquet`, `figures/` and
# `study.rrd`; `api.read_study(folder)` reads it back, finished or not.

# %%
sorted(p.name for p in out.iterdir())

# %%
again = api.read_study(out)
again.runs[["source", "condition", "seed", "step_size", "success_rate", "failures", "attribution_accuracy"]]

# %% [markdown]
# ## DuckDB
#
# `query` is `rlbmi study query`: read-only DuckDB SQL over the views `runs` and `trials` (a trial's grid values
# are its run's, joined on the key).

# %%
again.query(
    """
    select r.step_size, avg(t.success::int) as success, count(*) as trials
    from trials t join runs r using (source, condition, seed)
    group by all order by 1
    """
)

# %% [markdown]
# Anything else, a write or another file, is refused:

# %%
try:
    again.query("copy runs to 'elsewhere.csv'")
except ValueError as error:
    print(error)

# %% [markdown]
# ## pandas
#
# The same tables as DataFrames: the learning curve of each condition, averaged over seeds.

# %%
import matplotlib.pyplot as plt

trials = again.trials
curve = (
    trials.assign(success=trials["success"].astype(float))
    .groupby(["condition", "trial"])["success"]
    .mean()
    .groupby(level="condition")
    .transform(lambda s: s.rolling(5, min_periods=1).mean())
    .reset_index()
)
fig, ax = plt.subplots(figsize=(6, 3))
for condition, rows in curve.groupby("condition"):
    ax.plot(rows["trial"], rows["success"], label=condition)
ax.set(xlabel="trial", ylabel="success (mean over seeds, last 5)", ylim=(0, 1.05))
ax.legend()
plt.show()

# %%
again.show(height=480)
