"""Hardware-in-the-loop orchestration: scenarios, offline and bus runs, run records, figures, CLI."""
