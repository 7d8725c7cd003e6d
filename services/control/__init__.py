"""Control: the REST API, the receding-horizon episode loop, the episode store."""
