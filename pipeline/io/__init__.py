"""I/O at the edges: dataset names (layout), atomic writes, the output guard (outputs), provenance,
Arrow table contracts, JSON schemas, MCAP (one video reader, one rewrite) and Annex B (one
NAL-unit parser).

Shared by every stage; imports no stage package.
"""
