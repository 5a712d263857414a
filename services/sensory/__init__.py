"""Levels 1+2, the sensory service: where to look (saccadic MDP) and how the eye gets there."""
