"""Benchmarks: timings are printed (median, p95, ratios), never asserted."""
