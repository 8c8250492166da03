"""Reports: comparisons of runs, statistics, the paper's reproduction and the systems report.
Imports jobs and below."""
