"""Evaluator workers: one per configured evaluator, each answering structured multi-view VQA on its own key."""
