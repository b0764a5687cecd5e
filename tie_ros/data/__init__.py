"""data: recordings in, datasets out: bag reading and writing, scene files, the synthetic scenes, recording, bag2data, datasets."""
