"""Out-of-distribution evaluation: hand-placed cases (cases, suite) and the generated benchmark
(families, bench, stats, figures)."""
