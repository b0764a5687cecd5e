"""core: what every layer shares: episodes, pose maths, point clouds, config parsing, metrics, neighbour search, rigid fits, the scene geometry (constraints)."""
