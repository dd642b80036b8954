"""The live closed loop over Lab Streaming Layer (``rlbmi live``) and a simulated rig to drive it (``rlbmi stream``).

- ``assembler``: bins and markers -> trial states, every fault a logged reason (no pylsl);
- ``config``: a machine-only ``lsl_api.cfg`` (no pylsl: written before liblsl loads);
- ``lsl``: inlet readers in threads, outlets;
- ``session``: the decode loop, the observer process (analysis, Rerun, metrics), the NWB at the end;
- ``nwb``: the session as NWB that ``rlbmi replay`` decides on exactly as the live run did;
- ``journal``: the session appended as it goes, crash-safe, for ``rlbmi recover`` after a kill;
- ``stream``: a scenario's subject (or a recording) published on LSL, rewarded from the decoded actions.

Only the live commands import this package (it loads pylsl).
"""
