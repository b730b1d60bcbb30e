"""Token layout: which position of a backbone sequence plays which role.

Every compressor asks the layout, never a hard-coded offset, where the visual tokens of each
view are, which tokens are the instruction, and which positions the action head reads. When
a compressor drops or merges tokens, the layout is carried along by the same gather, so the
read-out still finds its positions whatever was removed.

Batches are *padded*: each sample keeps its own tokens, packed to the left in their original
order, and the row is padded on the right up to the longest sample (role ``PAD``). The
backbone masks padded keys; padded queries compute garbage that nobody reads.

The layout also carries, where it is known without reading the device, how many positions
of each role every row holds (:class:`HostCounts`): known when the layout is built from
segments, and after a gather whose counts were read once (the one read a shortening hook
pays, which also fixes the new width) or predicted on the host (TEAM's stage 2 keeps
exactly ``min(budget, visual)`` visual tokens per row). With them "is there padding", the
widths of packed index sets and the per-layer lengths need no device round trip.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace
from typing import Sequence

import torch
from torch import Tensor


class Role(enum.IntEnum):
    """Role of one sequence position."""

    PAD = 0
    BOS = 1
    VISUAL = 2
    PROPRIO = 3
    TEMPLATE = 4  # prompt words that are not the task instruction ("In: What action ...")
    INSTRUCTION = 5  # the task text inside the prompt
    ACTION = 6  # action placeholders
    STOP = 7


@dataclass(frozen=True)
class Segment:
    """A run of ``length`` positions with one role (``view`` set for visual runs)."""

    role: Role
    length: int
    view: int = -1
    readout: bool = False


#: columns of :class:`HostCounts`: one per :class:`Role` (by value), then the read-out count
_READOUT_COLUMN = len(Role)


@dataclass(frozen=True)
class HostCounts:
    """Per row, how many positions hold each :class:`Role` (and how many are read out), as
    host integers: what the loop and the methods ask instead of reading the device."""

    rows: tuple[tuple[int, ...], ...]  # [sample][role value..., readout]

    def count(self, *roles: Role) -> tuple[int, ...]:
        """Per row, the positions with any of ``roles``."""
        return tuple(sum(row[int(r)] for r in roles) for row in self.rows)

    def lengths(self) -> tuple[int, ...]:
        """Per row, the real (non-PAD) positions."""
        return tuple(sum(row[: _READOUT_COLUMN]) - row[int(Role.PAD)] for row in self.rows)

    def readout(self) -> tuple[int, ...]:
        return tuple(row[_READOUT_COLUMN] for row in self.rows)

    def with_counts(self, role: Role, per_row: Sequence[int]) -> "HostCounts":
        """The counts after each row's ``role`` count became ``per_row[b]`` (the rest unchanged)."""
        rows = []
        for row, n in zip(self.rows, per_row):
            new = list(row)
            new[int(role)] = int(n)
            rows.append(tuple(new))
        return HostCounts(tuple(rows))

    @staticmethod
    def of(roles: Tensor, readout: Tensor, keep: Tensor | None = None) -> "HostCounts":
        """Count (B, S) ``roles``/``readout`` where ``keep`` (all positions if None): ONE device read."""
        onehot = torch.nn.functional.one_hot(roles, len(Role))
        flags = torch.cat([onehot, readout.unsqueeze(-1).to(onehot.dtype)], dim=-1)
        if keep is not None:
            flags = flags * keep.unsqueeze(-1).to(flags.dtype)
        counts = flags.sum(dim=1)
        counts[:, int(Role.PAD)] = 0  # PAD is what a gather fills in, not what it keeps
        return HostCounts(tuple(tuple(r) for r in counts.tolist()))


@dataclass(frozen=True)
class TokenLayout:
    """Per-position roles of a (B, S) sequence.

    Attributes:
        roles: (B, S) long, a :class:`Role` per position.
        views: (B, S) long, view index of visual positions, -1 elsewhere.
        patches: (B, S) long, patch index (row-major in its view's grid) of visual
            positions, -1 elsewhere.
        readout: (B, S) bool, the positions whose final hidden states the action head reads,
            in order.
        num_views: views in the uncompressed input.
        grid: patches per side of each view's square grid.
        host: per-row role counts when known on the host (see the module docstring), else
            None: the queries that need them then read the device.
        buckets: the ladder of sequence widths a shortened sequence is padded up to (see
            :func:`bucket_width`); None: no padding beyond the longest row.
    """

    roles: Tensor
    views: Tensor
    patches: Tensor
    readout: Tensor
    num_views: int
    grid: int
    host: HostCounts | None = field(default=None, compare=False)
    buckets: tuple[int, ...] | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        shape = self.roles.shape
        if self.roles.dim() != 2:
            raise ValueError(f"layout.roles must be (B, S), got shape {tuple(shape)}")
        for name in ("views", "patches", "readout"):
            t = getattr(self, name)
            if t.shape != shape:
                raise ValueError(f"layout.{name} has shape {tuple(t.shape)}, expected {tuple(shape)}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_segments(
        cls, rows: Sequence[Sequence[Segment]], grid: int, device: torch.device | str | None = None
    ) -> "TokenLayout":
        """Build a layout from one list of segments per sample (rows padded on the right)."""
        if not rows:
            raise ValueError("layout needs at least one sample, got 0 rows")
        lengths = [sum(s.length for s in row) for row in rows]
        width = max(lengths)
        batch = len(rows)
        roles = torch.full((batch, width), int(Role.PAD), dtype=torch.long)
        views = torch.full((batch, width), -1, dtype=torch.long)
        patches = torch.full((batch, width), -1, dtype=torch.long)
        readout = torch.zeros((batch, width), dtype=torch.bool)
        num_views = 0
        counts = []
        for b, row in enumerate(rows):
            at = 0
            row_counts = [0] * (_READOUT_COLUMN + 1)
            for seg in row:
                if seg.length < 0:
                    raise ValueError(f"segment length must be >= 0, got {seg.length}")
                end = at + seg.length
                roles[b, at:end] = int(seg.role)
                if seg.role == Role.VISUAL:
                    if seg.length != grid * grid:
                        raise ValueError(
                            f"a visual segment must hold grid*grid = {grid * grid} patches, got {seg.length}"
                        )
                    views[b, at:end] = seg.view
                    patches[b, at:end] = torch.arange(seg.length)
                    num_views = max(num_views, seg.view + 1)
                if seg.readout:
                    readout[b, at:end] = True
                    row_counts[_READOUT_COLUMN] += seg.length
                if seg.role != Role.PAD:
                    row_counts[int(seg.role)] += seg.length
                at = end
            counts.append(tuple(row_counts))
        return cls(
            roles.to(device), views.to(device), patches.to(device), readout.to(device), num_views, grid,
            HostCounts(tuple(counts)),
        )

    # ------------------------------------------------------------------ queries
    @property
    def batch_size(self) -> int:
        return self.roles.shape[0]

    @property
    def seq_len(self) -> int:
        return self.roles.shape[1]

    @property
    def valid(self) -> Tensor:
        """(B, S) bool: real tokens (not padding)."""
        return self.roles != int(Role.PAD)

    def mask(self, *roles: Role) -> Tensor:
        """(B, S) bool: positions whose role is any of ``roles``."""
        out = torch.zeros_like(self.roles, dtype=torch.bool)
        for r in roles:
            out |= self.roles == int(r)
        return out

    @property
    def visual(self) -> Tensor:
        return self.mask(Role.VISUAL)

    def lengths(self) -> Tensor:
        """(B,) number of real tokens per sample."""
        return self.valid.sum(dim=1)

    def pack_roles(self, *roles: Role) -> tuple[Tensor, Tensor]:
        """:func:`pack_positions` of the positions with any of ``roles``: ``(index, valid)``,
        its width from the host counts when carried (no device read)."""
        return pack_positions(self.mask(*roles), self.host.count(*roles) if self.host is not None else None)

    def known_host(self) -> HostCounts:
        """The per-row role counts: the carried ones, or counted now (one device read)."""
        return self.host if self.host is not None else HostCounts.of(self.roles, self.readout)

    def bucket_width(self, length: int) -> int:
        """The width a sequence whose longest row holds ``length`` tokens is padded to."""
        return bucket_width(length, self.buckets)

    def padded_to(self, width: int) -> "TokenLayout":
        """This layout with PAD positions appended up to ``width`` (>= its width)."""
        extra = width - self.seq_len
        if extra < 0:
            raise ValueError(f"cannot pad a layout of width {self.seq_len} to {width}")
        if extra == 0:
            return self

        def grow(t: Tensor, fill: int | bool) -> Tensor:
            return torch.cat([t, torch.full((t.shape[0], extra), fill, dtype=t.dtype, device=t.device)], dim=1)

        return replace(
            self, roles=grow(self.roles, int(Role.PAD)), views=grow(self.views, -1), patches=grow(self.patches, -1),
            readout=grow(self.readout, False),
        )

    def with_host(self) -> "TokenLayout":
        """This layout carrying its host counts (counted now, one device read, if it had none),
        so that the layers after a gather ask nothing of the device."""
        return self if self.host is not None else replace(self, host=self.known_host())

    @property
    def padded(self) -> bool:
        """True if some position is padding: from the host counts when carried (no device read)."""
        if self.host is not None:
            return any(n < self.seq_len for n in self.host.lengths())
        return not bool(self.valid.all())

    def count(self, *roles: Role) -> Tensor:
        """(B,) number of positions with any of ``roles`` per sample."""
        return self.mask(*roles).sum(dim=1)

    def visual_per_view(self) -> Tensor:
        """(B, V) number of visual tokens left in each view."""
        onehot = torch.nn.functional.one_hot(self.views.clamp(min=0), self.num_views).bool()
        onehot &= self.visual.unsqueeze(-1)
        return onehot.sum(dim=1)

    @property
    def readout_count(self) -> Tensor:
        return self.readout.sum(dim=1)

    # ------------------------------------------------------------------ transformation
    def pack_index(
        self, keep: Tensor, counts: Sequence[int] | None = None, width: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Index that packs the kept positions of each row to the left, order preserved.

        Returns ``(index, valid)``: ``index`` (B, S') long into the old sequence (padded slots
        point at position 0), ``valid`` (B, S') bool. S' is the largest kept count
        (``max(counts)`` when the per-row kept counts are given: no device read), or
        ``width`` (a bucket, at least the largest count).
        """
        if keep.shape != self.roles.shape or keep.dtype != torch.bool:
            raise ValueError(
                f"keep must be a bool tensor of shape {tuple(self.roles.shape)}, "
                f"got {keep.dtype} {tuple(keep.shape)}"
            )
        return pack_positions(keep & self.valid, counts, width)

    def gather(self, index: Tensor, valid: Tensor, host: HostCounts | None = None) -> "TokenLayout":
        """The layout of the sequence ``old[:, index]`` with ``~valid`` slots as padding
        (``host``: its role counts, when the caller knows them)."""

        def take(t: Tensor, fill: int | bool) -> Tensor:
            out = torch.gather(t, 1, index)
            return torch.where(valid, out, torch.full_like(out, fill))

        return replace(
            self,
            roles=take(self.roles, int(Role.PAD)),
            views=take(self.views, -1),
            patches=take(self.patches, -1),
            readout=take(self.readout, False),
            host=host,
        )

    def to(self, device: torch.device | str) -> "TokenLayout":
        return replace(
            self,
            roles=self.roles.to(device),
            views=self.views.to(device),
            patches=self.patches.to(device),
            readout=self.readout.to(device),
        )


def pack_positions(
    mask: Tensor, host_counts: Sequence[int] | None = None, width: int | None = None
) -> tuple[Tensor, Tensor]:
    """Positions of the True entries of each row of a (B, S) bool mask, packed to the left.

    Returns ``(index, valid)``, both (B, W) with W the largest row count (or ``width``, at
    least that: a bucket): ``index`` holds the positions in order (padded slots point at
    0), ``valid`` marks the real slots. ``host_counts``: the per-row True counts when the
    caller knows them (the width then costs no device read; they must be right).
    """
    counts = mask.sum(dim=1)
    if width is None:
        if host_counts is not None:
            width = max(host_counts, default=0)
        else:
            width = int(counts.max().item()) if counts.numel() else 0
    # A stable sort puts the True positions first, each in its original order.
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :width]
    if order.shape[1] < width:  # a bucket wider than the sequence: padded slots
        order = torch.cat([order, order.new_zeros(order.shape[0], width - order.shape[1])], dim=1)
    valid = torch.arange(width, device=mask.device).unsqueeze(0) < counts.unsqueeze(1)
    return torch.where(valid, order, torch.zeros_like(order)), valid


def gather_tokens(x: Tensor, index: Tensor) -> Tensor:
    """``x[b, index[b]]`` for a (B, S, ...) tensor and a (B, S') index.

    Advanced indexing copies whole rows; ``torch.gather`` with an index expanded over the
    hidden size was several times slower on CPU at D = 4096.
    """
    rows = torch.arange(x.shape[0], device=x.device).unsqueeze(1)
    return x[rows, index]


def check_buckets(buckets: object) -> tuple[int, ...] | None:
    """``buckets`` as a strictly increasing tuple of positive ints (None stays None), or a ValueError."""
    if buckets is None:
        return None
    try:
        ladder = tuple(buckets)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"buckets must be None or a sequence of increasing positive integers, got {buckets!r}") from None
    if not ladder or any(isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in ladder) or any(
        a >= b for a, b in zip(ladder, ladder[1:])
    ):
        raise ValueError(f"buckets must be None or a non-empty sequence of increasing positive integers, got {buckets!r}")
    return ladder


def bucket_width(length: int, buckets: Sequence[int] | None) -> int:
    """The smallest bucket >= ``length``; ``length`` itself without a ladder or past its top
    (that input runs at its own width: the eager fallback of a compiled model)."""
    if buckets:
        for b in buckets:
            if b >= length:
                return b
    return length


def scatter_where(x: Tensor, index: Tensor, values: Tensor, where: Tensor) -> Tensor:
    """A copy of the (B, S, ...) ``x`` with ``x[b, index[b, j]] = values[b, j]`` where
    ``where[b, j]``; other slots write nothing. Unlike boolean-mask indexing it reads
    nothing back from the device: skipped slots go to one extra trash position."""
    b, s = x.shape[:2]
    trash = torch.full_like(index, s)
    grown = torch.cat([x, x.new_zeros((b, 1, *x.shape[2:]))], dim=1)
    rows = torch.arange(b, device=x.device).unsqueeze(1).expand_as(index)
    grown[rows, torch.where(where, index, trash)] = values
    return grown[:, :s]
