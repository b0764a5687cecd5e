"""sim: the one step function (model, rigid projection, constraint projection), rollouts, tracking corrections and checkpoints."""
