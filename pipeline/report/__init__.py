"""For analysts: the study's figures and SQL over an output folder."""
