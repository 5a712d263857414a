"""Level 3, proprio: the game in continuous time, the paddle moved by active inference."""
