"""Level 0, the world: MuJoCo Pong (core) and its Zenoh node."""
