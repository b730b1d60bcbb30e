"""The L1-regression action head: an MLP-ResNet over each chunk step's hidden states.

Module names follow the official ``action_head--*.pt`` files (``model.fc1``,
``model.mlp_resnet_blocks.N.ffn.{0,1}``, ...) so they load without renaming. LayerNorm uses
torch's default eps (1e-5), the activation is ReLU, and there is no tanh or clipping.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["MLPResNetBlock", "MLPResNet", "L1RegressionActionHead"]


class MLPResNetBlock(nn.Module):
    """``x + ReLU(Linear(LayerNorm(x)))``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """``LayerNorm -> fc1 -> ReLU -> blocks -> LayerNorm -> fc2``."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """(B, chunk * action_dim, D) read-out -> (B, chunk, action_dim) normalised actions.

    Each chunk step sees its ``action_dim`` consecutive hidden states concatenated.
    """

    def __init__(self, input_dim: int, hidden_dim: int, action_dim: int, chunk: int, num_blocks: int = 2) -> None:
        super().__init__()
        self.action_dim, self.chunk, self.input_dim = action_dim, chunk, input_dim
        self.model = MLPResNet(num_blocks, input_dim * action_dim, hidden_dim, action_dim)

    def forward(self, actions_hidden_states: Tensor) -> Tensor:
        b, n, d = actions_hidden_states.shape
        if n != self.chunk * self.action_dim or d != self.input_dim:
            raise ValueError(
                f"action head expects (B, {self.chunk * self.action_dim}, {self.input_dim}) hidden states, "
                f"got {tuple(actions_hidden_states.shape)}"
            )
        return self.model(actions_hidden_states.reshape(b, self.chunk, self.action_dim * d))
