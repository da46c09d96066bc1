"""Evaluation: STIR protocol, TAP-Vid metrics and latency summaries (see ``metrics``)."""
