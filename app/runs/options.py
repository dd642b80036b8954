"""The options of a run as the command line gives them (plain data: importing this module is free)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunOptions:
    """How a run is recorded and what it writes."""

    save: Path | None = None
    """Save the recording to this .rrd file."""
    serve: str | None = None
    """Serve a web viewer bound to this address."""
    connect: str | None = None
    """Stream to a running viewer at this URL ("" = the default address)."""
    headless: bool = False
    """Open no viewer."""
    projection: str = "pca"
    """"pca", "kernel_pca" or "lda": the plane of Fig. 3."""
    preimage: str = "conditional"
    """"conditional" or "plain": how Q is read off the plane (``app.analysis.projection.PREIMAGES``)."""
    grid_size: int = 128
    """Q image grid nodes per axis."""
    frame_every: int | None = None
    """Heavy frames every K trials (None: every trial)."""
    metrics: Path | None = None
    """Write the per-trial table here."""
    progress: bool = True
    """Show a progress bar on runs longer than a few seconds."""
