"""For analysts: the study's figures drawn from its tables, `pipeline query` (DuckDB views over
an output folder) and the command hints the pipeline prints. Reads outputs; never writes a table.
"""

from pipeline.report.figures import study_figures, write_figures

__all__ = ["study_figures", "write_figures"]
