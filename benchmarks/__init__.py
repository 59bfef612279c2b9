"""Benchmarks that print figures (`tadpole bench ...`); they are not timed tests."""
