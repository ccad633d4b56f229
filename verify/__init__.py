"""Verification of learned and hand-written shields: exhaustive, z3, sampled audits, reports."""
