"""Runs: the session pipeline every command builds its session through, and the run infrastructure around it.

A session is a source (``sources``: a scenario's closed loop, a recording's trials; ``epochs``: a recording over
many epochs and runs; ``app.live``: a live stream's trials), its decoder (from the source's settings), a list of
observers (``observers``: attribution, frames, recorder, table, progress) and an output plan (``plan``: the
viewer, the recording's file, the frame rate, the checks). ``pipeline.run_recorded`` runs one with its outputs
(``rlbmi run``, ``replay``); ``pipeline.drive`` runs one for its session and attribution alone (a comparison,
``compare``; the report, ``report``; a study's worker). ``options`` holds a run's options as the command line
gives them; ``signals`` what SIGINT / SIGTERM do in each phase; ``describe`` the recordings' descriptions.

Import arrows: ``app.cli`` and ``app.live`` use this package; it uses ``app.experiment``, ``app.analysis`` and
``app.viz``, never ``app.cli``.
"""
