"""The executor: the only service that moves the robot; it executes exactly the twin-validated segments."""
