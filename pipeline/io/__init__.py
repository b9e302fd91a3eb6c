"""I/O at the edges: schemas, atomic writes, provenance, Parquet."""
