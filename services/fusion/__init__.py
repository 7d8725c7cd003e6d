"""Fusion: one decision step. Fans renders and evaluator queries out in parallel and fuses them (paper Eq. 1-3, 7)."""
