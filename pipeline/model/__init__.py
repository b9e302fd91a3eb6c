"""The typed study: errors, the JSON schemas of its files, study.toml (tasks, rig, detector: one
loader), session.toml, task graph. Imports nothing of the pipeline's above it.

Owns the configuration types every stage reads; imports no stage package and does no
I/O beyond reading the study and session manifests.
"""
