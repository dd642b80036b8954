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
# # How to read the picture
#
# The paper's Fig. 3 shows, at one trial, the decoder's state of mind on one plane: the states seen so far,
# projected; the Q value of each action over the plane; the policy that follows. The workbench draws it at every
# trial and adds who failed. This notebook runs the `lapses` scenario (a subject who lapses in runs: a wrong
# target, or disengaged) and reads each part.

# %%
from app import api

result = api.run("lapses", seed=2, grid_size=64)
result.summary

# %%
result.show(height=700)

# %% [markdown]
# ## Fig. 3's parts
#
# - **The plane.** The states x(1), ..., x(t) seen up to the selected trial, projected on their first two
#   principal components W (`projection="kernel-pca"` or `"lda"` for the other planes). Outlined discs are the
#   states of successful trials, in their target's colour (the same colour in every view).
# - **Q per action.** The decoder after its update at trial t, Q^(t)(x̂, a), evaluated on a grid of the plane
#   through pre-images x̂ = mean + W y: one image per action, colour = Q on a scale shared by the actions,
#   white contour lines labelled with their value.
# - **Policy.** argmax over actions of Q^(t): each region of the plane in the colour of the action the decoder
#   would take there. A state on the wrong side of the boundary is a trial the decoder will get wrong.
# - **Failures.** With two targets, the paper's marks: stars are missed trials of the first target, filled dots
#   of the second (crosses in a target's colour with more targets).
# - **Fig. 2** below: success index (+1 / -1), running success rate, TD error and the Q values of the decoded
#   state, per trial; ground-truth lapses as asterisks.
#
# The recording's Legend view and About text say the same next to the views.
#
# ## Who failed
#
# A **halo** behind a failure says whom the causal attribution (the data up to that trial) blames: orange = the
# user (the state was not the target's: the subject lapsed), blue = the decoder (the state was the target's and
# the decoder got it wrong), grey = uncertain. The hindsight form judges every failure with the whole session.
# `api.attribute` gives both, per failed trial:

# %%
who = api.attribute(result)
who.trials

# %% [markdown]
# ## Agreement with the ground truth
#
# The simulated subject knows when it lapsed (`lapse`, never shown to the decoder). A failure on a lapsed trial is
# the user's; any other, the decoder's. How often each form of the attribution says so:

# %%
who.summary

# %%
import pandas as pd

known = who.trials.dropna(subset=["lapse"])
pd.crosstab(
    known["lapse"].map({True: "lapse (user)", False: "engaged (decoder)"}),
    known["attribution"].fillna("undetermined"),
    rownames=["truth"],
    colnames=["hindsight attribution"],
)

# %% [markdown]
# The model behind it and its validation over many seeds are in the site's *Who failed* page
# (docs/attribution.md); `benchmarks/attribution.py` measures the agreement on `lapses` and `near-targets`.
