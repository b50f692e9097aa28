"""Writing what a run produced: atomic files (``fileio``), and the tables, JSON and figures built on them."""
