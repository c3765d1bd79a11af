"""LeRobot datasets: the reader (lerobot_dataset), the batch order and frame cache (batches), the writer."""
