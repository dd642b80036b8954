"""The agent of the closed loop: Q-learning via kernel temporal difference, KTD(lambda), in torch.

``QKTD`` implements eqs. (1)-(3) of the paper with the Gaussian kernel and adaptive kernel size of its
Section IV, plus QKLMS quantization to bound the dictionary in long sessions.
"""

from __future__ import annotations

from decoder.qktd import QKTD

__all__ = ["QKTD"]
