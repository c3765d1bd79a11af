"""Speed ratios in one run (speed: python -m bench), how they are measured (timing), the table (report)."""
