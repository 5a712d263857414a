"""Baseline players (random, tracker, intercept): a pure core and its Zenoh node."""
