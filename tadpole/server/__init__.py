"""Reward server: the pure reward math, scorers behind one interface, batching, gRPC."""
