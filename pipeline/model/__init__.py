"""The typed study: errors, study.toml (tasks, rig, detector: one loader), session.toml, task graph.

Owns the configuration types every stage reads; imports no stage package and does no
I/O beyond reading the study and session manifests.
"""
