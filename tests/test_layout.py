"""TokenLayout: construction, packing with padding, and carrying roles through a gather."""

from __future__ import annotations

import pytest
import torch

from team_vla.compress import Role, Segment, SequenceState, TokenLayout
from team_vla.compress.layout import pack_positions


def small_layout() -> TokenLayout:
    rows = [
        [Segment(Role.BOS, 1), Segment(Role.VISUAL, 4, view=0), Segment(Role.VISUAL, 4, view=1), Segment(Role.INSTRUCTION, 2), Segment(Role.ACTION, 2, readout=True)],
        [Segment(Role.BOS, 1), Segment(Role.VISUAL, 4, view=0), Segment(Role.VISUAL, 4, view=1), Segment(Role.INSTRUCTION, 4), Segment(Role.ACTION, 2, readout=True)],
    ]
    return TokenLayout.from_segments(rows, grid=2)


def test_from_segments_roles_views_patches_and_padding() -> None:
    lay = small_layout()
    assert lay.roles.shape == (2, 15)
    assert lay.lengths().tolist() == [13, 15]
    assert lay.roles[0, 13:].tolist() == [Role.PAD, Role.PAD]
    assert lay.views[0, 1:9].tolist() == [0] * 4 + [1] * 4
    assert lay.patches[0, 1:9].tolist() == [0, 1, 2, 3] * 2
    assert lay.visual_per_view().tolist() == [[4, 4], [4, 4]]
    assert lay.readout_count.tolist() == [2, 2]
    assert lay.num_views == 2


def test_pack_and_gather_keep_order_and_roles() -> None:
    lay = small_layout()
    keep = ~lay.visual
    keep[0, 2] = keep[1, 7] = True
    index, valid = lay.pack_index(keep)
    assert valid.sum(dim=1).tolist() == [6, 8]
    new = lay.gather(index, valid)
    assert new.visual_per_view().tolist() == [[1, 0], [0, 1]]
    assert new.patches[0][new.visual[0]].tolist() == [1]
    assert new.readout_count.tolist() == [2, 2]
    assert not new.valid[0, 6:].any()


def test_pack_positions() -> None:
    mask = torch.tensor([[False, True, True, False], [True, False, False, False]])
    index, valid = pack_positions(mask)
    assert index.tolist() == [[1, 2], [0, 0]]
    assert valid.tolist() == [[True, True], [True, False]]


def test_state_select_gathers_hidden_and_positions_and_is_identity_when_all_kept() -> None:
    lay = small_layout()
    hidden = torch.randn(2, 15, 3)
    pos = torch.arange(15).expand(2, 15).clone()
    state = SequenceState(hidden, pos, lay)
    assert state.select(lay.valid) is state or torch.equal(state.select(lay.valid).hidden[1], hidden[1])
    keep = ~lay.visual & lay.valid
    out = state.select(keep)
    assert out.position_ids[1].tolist() == [0, 9, 10, 11, 12, 13, 14]
    torch.testing.assert_close(out.hidden[1], hidden[1, out.position_ids[1]])


def test_bad_layouts() -> None:
    with pytest.raises(ValueError, match="grid\\*grid"):
        TokenLayout.from_segments([[Segment(Role.VISUAL, 3, view=0)]], grid=2)
    with pytest.raises(ValueError, match="at least one sample"):
        TokenLayout.from_segments([], grid=2)
    lay = small_layout()
    with pytest.raises(ValueError, match="keep must be a bool tensor"):
        lay.pack_index(torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="position_ids has shape"):
        SequenceState(torch.zeros(2, 15, 3), torch.zeros(2, 14, dtype=torch.long), lay)
