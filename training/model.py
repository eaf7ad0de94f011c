"""The pose network (torch) and the LightningModule that trains it.

`PoseNet` maps q (SI units) to the pose; standardisation of inputs and outputs lives inside it
as buffers, so the exported artifact is self-contained (docs/model-artifact.md).
"""

from __future__ import annotations

import itertools

import lightning as L
import numpy as np
import torch
from torch import nn

from kinematics.accuracy import CONSTANT_STD, regression_metrics
from kinematics.names import INPUTS, POSE
from training.config import ModelConfig, OptimConfig

ACTIVATION = {"sigmoid": nn.Sigmoid, "tanh": nn.Tanh, "silu": nn.SiLU, "gelu": nn.GELU}
N_INPUTS, N_OUTPUTS = len(INPUTS), len(POSE)


class PoseNet(nn.Module):
    """MLP q -> (x, y, phi) with fixed standardisation and optional input batch normalisation."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        widths = [N_INPUTS, *config.hidden, N_OUTPUTS]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.activation = ACTIVATION[config.activation]()
        self.input_norm = nn.BatchNorm1d(N_INPUTS) if config.normalisation == "batchnorm" else None
        for side, size in (("input", N_INPUTS), ("output", N_OUTPUTS)):
            self.register_buffer(f"{side}_mean", torch.zeros(size))
            self.register_buffer(f"{side}_std", torch.ones(size))
        for layer in self.layers:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.constant_(layer.bias, config.bias_init)

    def set_statistics(self, inputs: np.ndarray, targets: np.ndarray) -> None:
        """Standardisation from the training split. A constant input (one fixed configuration:
        std at rounding level) gets std 1, since it carries no information to scale; dividing by
        its rounding noise would blow float32-vs-float64 differences up to nonsense."""
        std = inputs.std(axis=0)
        self.input_mean.copy_(torch.as_tensor(inputs.mean(axis=0)))
        self.input_std.copy_(torch.as_tensor(np.where(std > CONSTANT_STD, std, 1.0)))
        self.output_mean.copy_(torch.as_tensor(targets.mean(axis=0)))
        self.output_std.copy_(torch.as_tensor(targets.std(axis=0)))

    def standardised(self, q: torch.Tensor) -> torch.Tensor:
        """The network in standardised output units (what the loss sees)."""
        h = (q - self.input_mean) / self.input_std
        if self.input_norm is not None:
            h = self.input_norm(h)
        for layer in self.layers[:-1]:
            h = self.activation(layer(h))
        return self.layers[-1](h)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.standardised(q) * self.output_std + self.output_mean

    def export_state(self) -> dict[str, torch.Tensor]:
        """The artifact's tensors: batch normalisation (inference mode) folded into the input
        standardisation, which is exact because both are affine."""
        mean, std = self.input_mean.double(), self.input_std.double()
        if self.input_norm is not None:
            bn = self.input_norm
            gain = bn.weight.detach().double() / (std * torch.sqrt(bn.running_var.double() + bn.eps))
            if torch.any(gain == 0):
                raise ValueError("batch normalisation has a zero gain; the network ignores an input and cannot be exported")
            mean = mean + std * bn.running_mean.double() - bn.bias.detach().double() / gain
            std = 1.0 / gain
        state = {
            f"layers.{i}.{p}": getattr(layer, p).detach().float().contiguous()
            for i, layer in enumerate(self.layers)
            for p in ("weight", "bias")
        }
        state |= {
            "input_mean": mean.float(),
            "input_std": std.float(),
            "output_mean": self.output_mean.float().clone(),
            "output_std": self.output_std.float().clone(),
        }
        return state


class PoseRegressor(L.LightningModule):
    """Trains `PoseNet` on standardised targets, each sample's squared error times its training weight; the train loss
    weighted (what is minimised) and unweighted, and validation R^2 and MSE both ways, per epoch in the logs."""

    def __init__(self, model: ModelConfig, optim: OptimConfig) -> None:
        super().__init__()
        self.save_hyperparameters({"model": model.__dict__, "optim": optim.__dict__})
        self.optim = optim
        self.net = PoseNet(model)
        self._val: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def losses(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The configured loss of a batch (q, poses, weights), weighted and unweighted; equal when every weight is 1."""
        q, pose, weight = batch
        target = (pose - self.net.output_mean) / self.net.output_std
        squared = (self.net.standardised(q) - target) ** 2
        weighted = squared * weight[:, None]
        if self.optim.loss == "half_sse":
            return 0.5 * weighted.sum(), 0.5 * squared.sum()
        return weighted.mean(), squared.mean()

    def training_step(self, batch, batch_idx: int) -> torch.Tensor:
        loss, unweighted = self.losses(batch)
        self.log("train_loss", loss, prog_bar=True, on_step=False, on_epoch=True, sync_dist=True)
        self.log("train_loss_unweighted", unweighted, on_step=False, on_epoch=True, sync_dist=True)
        return loss

    def validation_step(self, batch, batch_idx: int) -> None:
        q, pose, weight = batch
        self._val.append((self.net(q).double(), pose.double(), weight.double()))

    def on_validation_epoch_end(self) -> None:
        if not self._val:
            return
        predicted, truth, weight = (torch.cat(parts).cpu().numpy() for parts in zip(*self._val))
        self._val.clear()
        r2 = regression_metrics(predicted, truth)["r2"]
        self.log("val_r2", float("nan") if r2 is None else r2, prog_bar=True, sync_dist=True)
        losses = standardised_mse(predicted, truth, weight, self.net.output_std.double().cpu().numpy())
        self.log("val_mse", losses["weighted_mse"], sync_dist=True)
        self.log("val_mse_unweighted", losses["mse"], sync_dist=True)

    def configure_optimizers(self):
        optimiser = torch.optim.Adam(self.parameters(), lr=self.optim.lr, weight_decay=self.optim.weight_decay)
        if self.optim.schedule == "constant":
            return optimiser
        steps = self.trainer.estimated_stepping_batches
        if self.optim.schedule == "onecycle":
            schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=self.optim.lr, total_steps=steps)
        else:
            schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=steps)
        return {"optimizer": optimiser, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}


def standardised_mse(predicted: np.ndarray, truth: np.ndarray, weight: np.ndarray, scale: np.ndarray) -> dict[str, float]:
    """Mean squared error in standardised units (error / the training targets' std), plain and weighted by the samples'
    training weights (sum of w |e|^2 over 3 sum of w): what the loss sees, comparable across datasets and weightings."""
    squared = (((predicted - truth) / scale) ** 2).mean(axis=1)
    return {"mse": float(squared.mean()), "weighted_mse": float(np.sum(weight * squared) / np.sum(weight))}
