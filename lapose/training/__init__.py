"""Training of the pose network and the scale net (docs/training.md)."""
from .trainer import (LOSS_TERMS, OptimConfig, TrainConfig, TrainResult, build_optimizer, centralise_gradients,
                      evaluate_loss, lr_factor, pose_losses, read_log, train, train_scale)

__all__ = [name for name in dir() if not name.startswith("_")]
