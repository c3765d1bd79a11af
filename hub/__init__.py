"""What makes a checkpoint of ours usable elsewhere: its hub model card (model_card) and the export to a
lerobot 0.3.2 SmolVLA or pi0 checkpoint (lerobot_export: python -m checkpoint export --to lerobot RUN OUT)."""
