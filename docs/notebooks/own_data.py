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
# # Your own data: an NWB and a MAT file
#
# `api.replay` (`rlbmi replay`) runs the decoder through a recorded session as if in closed loop: reward +1 when
# the decoded action is the recorded target. The file's extension picks the reader (NWB, NPZ, CSV, MAT). Here we
# write two example files, replay each, then learn one over several epochs and Monte Carlo runs with a held-out
# test set, and draw the learning curves.

# %%
import tempfile
from pathlib import Path

import numpy as np
import scipy.io

from app import api
from app.recordings.examples import synthetic_recording, write_example_nwb

folder = Path(tempfile.mkdtemp(prefix="rlbmi-own-data-"))

# %% [markdown]
# ## NWB
#
# A two-target session: 14 units with Poisson spike trains, a trials table with `start_time`, `stop_time`,
# `go_cue_time`, `target` and the outcome each trial had when recorded. The state of a trial is each unit's
# firing rate over `window_secs` after the go cue.

# %%
nwb = write_example_nwb(folder / "session.nwb", n_trials=40, seed=0)
single = api.replay(nwb, seed=0, grid_size=48)
single.summary["line"]

# %% [markdown]
# A replay of a file with outcomes adds `recorded_success`: how the trial went when it was recorded.

# %%
single.trials[["trial", "target", "action", "success", "recorded_success", "attribution"]].head(8)

# %%
single.show(height=560)

# %% [markdown]
# ## MAT
#
# A states matrix (trials x units, Hz) and a target vector, as the Bae lab's files hold them (v5 through scipy.io;
# v7.3 files are read through h5py). Variables with other names are named with `read={"states_variable": ...}`.

# %%
data = synthetic_recording(n_trials=120, n_units=20, n_targets=4, seed=1, baseline_hz=8.0, depth_hz=8.0)
mat = folder / "session.mat"
scipy.io.savemat(mat, {"rates": data.states, "goal": np.asarray(data.targets, dtype=float) + 1})

# %% [markdown]
# Epochs and runs: each run draws its own held-out set (20% of the trials, stratified by target, never learned
# from, decoded greedily after every epoch) and its own trial order per epoch; the decoder carries over across
# the epochs of a run.

# %%
learned = api.replay(
    mat,
    read={"states_variable": "rates", "targets_variable": "goal"},
    epochs=6,
    runs=3,
    test_fraction=0.2,
    seed=1,
    grid_size=32,
)
learned.summary["line"]

# %%
learned.trials.head()

# %% [markdown]
# ## Learning curves
#
# `curves` is `--summary`: the success of every run, epoch and split. Their mean over runs, train and test:

# %%
import matplotlib.pyplot as plt

curves = learned.curves
mean = curves.groupby(["split", "epoch"])["success"].agg(["mean", "min", "max"]).reset_index()
fig, ax = plt.subplots(figsize=(6, 3))
for split, rows in mean.groupby("split"):
    ax.plot(rows["epoch"], rows["mean"], marker="o", label=split)
    ax.fill_between(rows["epoch"], rows["min"], rows["max"], alpha=0.2)
ax.set(xlabel="epoch", ylabel="success", ylim=(0, 1.05), title="4 targets, 3 runs (min-max shaded)")
ax.legend()
plt.show()

# %% [markdown]
# The recording has `epoch` and `run` timelines beside `trial`, every run's curves and Fig. 3 at the end of every
# epoch (the first run drawn trial by trial; `draw_runs="all"` for every run).

# %%
learned.show(height=560)

# %% [markdown]
# A format option given with a file it does not apply to is refused, naming it:

# %%
try:
    api.replay(mat, read={"window_secs": 1.0})
except ValueError as error:
    print(error)
