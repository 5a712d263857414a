"""Inference engines: discrete MDP, generalised filtering with action, Bayesian model reduction."""
