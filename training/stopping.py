"""Why a fit stopped, in the words the card (`training.stopped`), `fit`'s summary and the retraining report use."""

from __future__ import annotations

STOPPED = {
    "max_epochs": "every epoch ran",
    "max_minutes": "stopped by the time cap (trainer.max_minutes)",
    "other": "stopped by Lightning before the last epoch",
}


def stopped_summary(training: dict) -> str:
    """'20 of 20 epochs, every epoch ran' from a card's `training` section."""
    return f"{training['epochs']} of {training['max_epochs']} epochs, {STOPPED[training['stopped']]}"
