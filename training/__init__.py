"""Lightning training of the pose network, model artifacts, registry and scheduled retraining."""
