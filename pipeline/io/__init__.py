"""I/O at the edges: dataset names (layout), atomic writes, the output guard (outputs), provenance,
Arrow table contracts, MCAP (one video reader, one rewrite) and Annex B (one
NAL-unit parser), the pasteable commands it prints (hints).

Shared by every stage; imports no stage package.
"""
