"""ToMeSD-style merge and unmerge around each tower block (Bolya & Hoffman, CVPRW 2023).

From ``dbolya/tomesd`` @27a14a3 (read for the rules; the code is ours): every block
computes a matching from its *input* tokens (``compute_merge(x)``, ``tomesd/patch.py``
L10-40, L59), merges the normed input of a branch, runs the branch on the merged tokens
and unmerges its output before the residual (L62-64), so the residual stream keeps every
token and nothing needs unmerging at the tower's output. The matching
(:func:`team_vla.ops.bipartite.grid_dst_matching`, ``tomesd/merge.py`` L20-97): one
destination per ``sy x sx`` cell of the patch grid, random within the cell unless
``use_rand=False`` (top-left), each source to its most similar destination, the
``r = int(patches * ratio)`` best merge (``patch.py`` L20); a merged token is the plain
mean (``scatter_reduce(mean)``, ``merge.py`` L105), its sources get its output back (L109-124).

Defaults as ``apply_patch`` (``patch.py`` L181-189): ``ratio=0.5``, ``sx=sy=2``,
``use_rand=True``, ``merge_attn=True``, ``merge_mlp=False`` (cross-attention: towers have none).

Deviations: tomesd draws its random cells from a generator kept across calls and turns
randomness off for an odd batch (L28-30, for Stable Diffusion's prompted/unprompted pairs);
here the cells come from a generator seeded with ``seed`` (the same draws at every call,
so drawn once per tower shape, at attach time: no generator inside a compiled graph) and
serve every sample, so a query's result never depends on earlier queries or on its batch
(determinism; batch = singles). Prefix tokens (CLS, registers) take no part (tomesd
has none). ``max_downsample`` has no meaning in a single-scale ViT. Sums in float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from team_vla.compress.towers import Branch, TowerMethod, TowerState, register_tower_method
from team_vla.methods.options import MethodOptions, check_bool, check_float, check_int
from team_vla.ops.bipartite import Matching, grid_dst_matching, merge_in_place, slot_map


@dataclass(frozen=True)
class TowerToMeSDOptions(MethodOptions):
    """Attributes:
    ratio: share of the patch tokens merged in each merged branch, in [0, 1 - 1/(sx*sy)].
    sx, sy: destination stride on the patch grid.
    use_rand: a random destination per cell (seeded by ``seed``), else the top-left one.
    seed: the cells' seed, re-applied at every call.
    merge_attn / merge_mlp: which branches run merged.
    """

    ratio: float = 0.5
    sx: int = 2
    sy: int = 2
    use_rand: bool = True
    seed: int = 0
    merge_attn: bool = True
    merge_mlp: bool = False

    def __post_init__(self) -> None:
        check_int("sx", self.sx, 1, 64)
        check_int("sy", self.sy, 1, 64)
        check_float("ratio", self.ratio, 0.0, 1.0 - 1.0 / (self.sx * self.sy))
        check_bool("use_rand", self.use_rand)
        check_int("seed", self.seed, 0)
        check_bool("merge_attn", self.merge_attn)
        check_bool("merge_mlp", self.merge_mlp)


class TowerToMeSD(TowerMethod):
    name = "tomesd"

    def __init__(self, options: TowerToMeSDOptions) -> None:
        super().__init__()
        if not isinstance(options, TowerToMeSDOptions):
            raise ValueError(f"options must be TowerToMeSDOptions, got {type(options).__name__}")
        self.options = options
        self._cells: dict[tuple[int, int, int], list[Tensor]] = {}

    def check_tower(self, num_blocks: int, num_tokens: int, prefix: int, grid: tuple[int, int]) -> None:
        self.cells(num_blocks, grid)  # drawn here, at attach time: no generator inside a compiled graph

    def cells(self, num_blocks: int, grid: tuple[int, int]) -> list[Tensor]:
        """Per block, the (h // sy, w // sx) destination cell choices: the same every call (the
        generator starts from ``seed`` each call), so drawn once per tower shape and kept."""
        key = (num_blocks, *grid)
        if key not in self._cells:
            o = self.options
            g = torch.Generator().manual_seed(o.seed)
            shape = (grid[0] // o.sy, grid[1] // o.sx)
            self._cells[key] = [torch.randint(o.sx * o.sy, shape, generator=g) for _ in range(num_blocks)]
        return self._cells[key]

    def _r(self, grid: tuple[int, int]) -> int:
        o = self.options
        sources = grid[0] * grid[1] - (grid[0] // o.sy) * (grid[1] // o.sx)
        return min(int(grid[0] * grid[1] * o.ratio), sources)

    def _merged(self, branch: Branch) -> bool:
        return self.options.merge_attn if branch == "attn" else self.options.merge_mlp

    def lengths(self, num_blocks: int, prefix: int, grid: tuple[int, int]) -> list[tuple[int, int]]:
        n = prefix + grid[0] * grid[1]
        r = self._r(grid)
        return [(n - r if self.options.merge_attn else n, n - r if self.options.merge_mlp else n)] * num_blocks

    def matching_flops(self, num_blocks: int, prefix: int, grid: tuple[int, int], head_dim: int, width: int) -> float:
        """Per block, the sources x destinations cosine matrix of the block input (``width`` wide)."""
        if self._r(grid) <= 0 or not (self.options.merge_attn or self.options.merge_mlp):
            return 0.0
        dst = (grid[0] // self.options.sy) * (grid[1] // self.options.sx)
        return num_blocks * 2.0 * (grid[0] * grid[1] - dst) * dst * width

    def begin(self, state: TowerState) -> TowerState:
        if self.options.use_rand:
            state.carry["cells"] = self.cells(state.num_blocks, state.grid)
        return state

    def acts_at(self, i: int, state: TowerState) -> bool:
        return self._r(state.grid) > 0 and (self.options.merge_attn or self.options.merge_mlp)

    def before_block(self, i: int, state: TowerState) -> TowerState:
        o = self.options
        choice = state.carry["cells"][i] if o.use_rand else None
        matching = grid_dst_matching(state.hidden, state.grid, (o.sy, o.sx), self._r(state.grid), choice, state.prefix)
        state.scratch["matching"] = matching
        state.scratch["slots"] = slot_map(matching, state.hidden.shape[1])
        return state

    def merge_branch(self, i: int, branch: Branch, h: Tensor, state: TowerState) -> Tensor:
        if not self._merged(branch):
            return h
        m: Matching = state.scratch["matching"]
        ones = torch.ones(h.shape[:2], dtype=torch.float32, device=h.device)
        merged, _ = merge_in_place(h, ones, m.src, m.dst)
        return torch.gather(merged, 1, m.order[..., None].expand(-1, -1, h.shape[-1]))

    def unmerge_branch(self, i: int, branch: Branch, out: Tensor, state: TowerState) -> Tensor:
        if not self._merged(branch):
            return out
        slots: Tensor = state.scratch["slots"]
        return torch.gather(out, 1, slots[..., None].expand(-1, -1, out.shape[-1]))


register_tower_method(
    "tomesd", TowerToMeSDOptions, TowerToMeSD,
    "ToMeSD around each tower block: merge a branch's input on a strided grid partition, unmerge its output",
)
