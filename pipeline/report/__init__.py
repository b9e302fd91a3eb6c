"""For analysts: the study's figures drawn from its tables, `pipeline query` (DuckDB views over
an output folder) and the command hints the pipeline prints. Reads outputs; never writes a table.
"""

from pipeline.report.figures import study_figures, write_figures
from pipeline.report.labels import method_label, method_role, methods_in_role, ordered_methods

__all__ = ["method_label", "method_role", "methods_in_role", "ordered_methods", "study_figures",
           "write_figures"]
