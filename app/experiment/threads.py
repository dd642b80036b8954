"""One thread policy for the process: numpy's BLAS and torch share the cores without oversubscribing them.

A headless session is a loop of small calls: a kernel sum over the decoder's dictionary (torch), a few small
matrix products and factorisations of the attribution (numpy, OpenBLAS). Each library keeps its own thread pool,
and idle pool threads spin for a while after each call; with both pools at the core count they busy-wait on the
cores the other needs (measured on 2 cores: a 98-unit, 800-centre kernel sum took 0.6 ms in the loop against
0.1 ms alone, and user time exceeded wall time). The policy, applied where a headless run starts
(``rlbmi run`` / ``rlbmi replay``, ``app.experiment.loop.trials`` / ``run_session``, ``replay_loop``):

- numpy's BLAS pool (threadpoolctl): 1 thread. The loop's numpy work per call is at most a
  d x d factorisation (d <= ``app.analysis.attribution.inputs.DENSE_MAX_UNITS`` = 256), too small to repay a parallel
  region.
- torch: 1 thread while a kernel sum (units x dictionary size, multiply-adds) is below ``PARALLEL_WORK``
  (4 million: below it a parallel region's start-up, tens of microseconds, costs more than it saves);
  above, every core the process may run on (the kernel sum is then the only parallel work).

``apply_thread_policy`` returns what it set and does nothing when the same policy is already in force (its cost
is then a comparison), so a study worker running thousands of sessions pays it once.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from threadpoolctl import threadpool_limits

__all__ = ["PARALLEL_WORK", "ThreadPolicy", "apply_thread_policy", "choose_thread_policy"]

PARALLEL_WORK = 4_000_000
"""Multiply-adds of one kernel sum (units x dictionary size) from which torch gets every core."""


@dataclass(frozen=True)
class ThreadPolicy:
    """The threads each library may use."""

    torch_threads: int
    """torch's intra-op threads (``torch.set_num_threads``)."""
    blas_threads: int
    """numpy's BLAS threads (threadpoolctl)."""

    def __post_init__(self) -> None:
        for name in ("torch_threads", "blas_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the system has one)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return max(os.cpu_count() or 1, 1)


def choose_thread_policy(*, n_units: int, n_centers: int) -> ThreadPolicy:
    """The policy for a session whose states have ``n_units`` and whose dictionary reaches ``n_centers``."""
    if n_units < 0 or n_centers < 0:
        raise ValueError(f"n_units and n_centers must be >= 0, got {n_units} and {n_centers}")
    work = int(n_units) * int(n_centers)
    return ThreadPolicy(torch_threads=available_cores() if work >= PARALLEL_WORK else 1, blas_threads=1)


_in_force: dict[str, ThreadPolicy] = {}


def apply_thread_policy(*, n_units: int, n_centers: int) -> ThreadPolicy:
    """Choose the policy (``choose_thread_policy``) and put it in force for the whole process."""
    policy = choose_thread_policy(n_units=n_units, n_centers=n_centers)
    if _in_force.get("policy") == policy:
        return policy
    # Not as a context manager: the limit stays until the next policy. BLAS only: torch's OpenMP pool is torch's.
    threadpool_limits(limits=policy.blas_threads, user_api="blas")
    if torch.get_num_threads() != policy.torch_threads:
        torch.set_num_threads(policy.torch_threads)
    _in_force["policy"] = policy
    return policy
