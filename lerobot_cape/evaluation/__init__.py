"""Evaluation: the paper's comparison (Table I), its ablations, and the reports built from them."""
