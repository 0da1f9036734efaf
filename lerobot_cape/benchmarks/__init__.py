"""Speed benchmarks: scripts that print their figures (run them; they are not tests)."""
