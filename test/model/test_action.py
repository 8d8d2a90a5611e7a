"""Action tokenizer: bins, clipping, masks, fixed sinusoidal rows (doe_ros/model/action.py)."""

import numpy as np
import pytest
import torch
from torch import nn

from doe_ros.model.action import (ActionConfig, ActionTokenizer, freeze_rows, frozen_row_ids, frozen_rows,
                                  init_number_rows, sinusoidal_rows)
from doe_ros.model.vocab import chameleon_layout, compact_layout


@pytest.fixture(params=["chameleon", "compact"])
def tok(request):
    layout = chameleon_layout() if request.param == "chameleon" else compact_layout(64, 100)
    return ActionTokenizer(ActionConfig(), layout)


def test_reference_ids():
    # reference/doe1_lumina.md "Implications" 6: id = round((v+20)*50) + 10504, yaw id = round((yaw+1.7)*100) + 15004
    t = ActionTokenizer(ActionConfig(), chameleon_layout())
    assert t.encode_waypoint((1.0, -0.5, 0.1)) == [10004, 11554, 11479, 15184, 10005]
    assert t.encode_waypoint((-20.0, 59.98, -1.7)) == [10004, 10504, 14503, 15004, 10005]
    assert t.clip_count == 0


def test_round_trip_inside_range(tok):
    rng = np.random.default_rng(0)
    plan = np.stack([rng.uniform(-19.99, 59.97, 200), rng.uniform(-19.99, 59.97, 200),
                     rng.uniform(-1.695, 1.685, 200)], axis=1)
    ids = tok.encode_plan(plan)
    assert len(ids) == 5 * len(plan)
    back = tok.decode_plan(ids)
    assert np.abs(back[:, :2] - plan[:, :2]).max() <= 0.01 + 1e-9
    assert np.abs(back[:, 2] - plan[:, 2]).max() <= 0.005 + 1e-9
    assert tok.clip_count == 0
    np.testing.assert_allclose(tok.decode_waypoint(tok.encode_waypoint(plan[3])), back[3])


def test_out_of_range_clips_and_counts(tok):
    ids = tok.encode_plan([[100.0, -30.0, 2.5], [0.0, 0.0, 0.0]])
    assert tok.clip_count == 3
    back = tok.decode_plan(ids)
    np.testing.assert_allclose(back[0], [59.98, -20.0, 1.69], atol=1e-9)
    np.testing.assert_allclose(back[1], [0.0, 0.0, 0.0], atol=1e-9)
    tok.value_to_number_id(1000.0)
    assert tok.clip_count == 4


def test_decode_rejects_bad_blocks(tok):
    ids = tok.encode_waypoint((1.0, 2.0, 0.0))
    with pytest.raises(ValueError, match="BOA"):
        tok.decode_plan([ids[1]] + ids[1:])
    np.testing.assert_allclose(tok.decode_plan([ids[1]] + ids[1:], strict=False), [[1.0, 2.0, 0.0]], atol=1e-9)
    with pytest.raises(ValueError, match="multiple of 5"):
        tok.decode_plan(ids[:4])
    with pytest.raises(ValueError, match="yaw"):
        tok.decode_plan(ids[:3] + [ids[1]] + ids[4:])
    with pytest.raises(ValueError, match=r"\(p, 3\)"):
        tok.encode_plan(np.zeros((2, 2)))


def test_numbers_share_xy_bins(tok):
    i = tok.value_to_number_id(12.34)
    assert tok.is_number(i) and tok.number_value(i) == 12.34
    assert i == tok.encode_waypoint((12.34, 0, 0))[1]
    assert tok.number_value(tok.value_to_number_id(-1.5)) == -1.5
    with pytest.raises(ValueError):
        tok.number_value(tok.layout.yaw_start)


def test_mask_ids(tok):
    m = tok.mask_ids()
    base = tok.layout.mask_base
    assert m == [base + i for i in range(5) for _ in range(5)]
    assert tok.mask_ids(2, per_step=3) == [base] * 3 + [base + 1] * 3
    with pytest.raises(ValueError):
        tok.mask_ids(6)


def test_chameleon_mask_ids_match_reference():
    # reference 1.5: future frame i -> 5 copies of <reserved{14696+i}> = id 14700+i
    assert ActionTokenizer(ActionConfig(), chameleon_layout()).mask_ids()[::5] == [14700, 14701, 14702, 14703, 14704]


def test_sinusoidal_rows_metric():
    layout = compact_layout(16, 32)
    ids, w = sinusoidal_rows(layout, 64)
    assert ids.shape == (4340,) and w.shape == (4340, 64) and w.dtype == torch.float32
    xy = w[:4000]
    t = ActionTokenizer(ActionConfig(), layout)
    row = {v: t.value_to_number_id(v) - layout.xy_start for v in (0.0, 0.02, 0.5, 5.0, 40.0)}
    d = {v: float((xy[row[v]] - xy[row[0.0]]).norm()) for v in (0.02, 0.5, 5.0, 40.0)}
    assert 0 < d[0.02] < d[0.5] < d[5.0] < d[40.0]
    # the vector depends on the value, not on where the layout puts the bins
    ids_c, w_c = sinusoidal_rows(chameleon_layout(), 64)
    assert torch.equal(w, w_c) and ids_c[0] == 10504 and ids[0] == layout.xy_start
    # 0 m and 0 rad are t = 0: sin columns 0, cos columns 1
    zero = xy[row[0.0]]
    assert torch.allclose(zero[0::2], torch.zeros(32)) and torch.allclose(zero[1::2], torch.ones(32))
    yaw = w[4000:]
    d_yaw = [float((yaw[170 + k] - yaw[170]).norm()) for k in (1, 10, 100)]
    assert d_yaw == sorted(d_yaw) and d_yaw[0] > 0


def test_frozen_rows_survive_backward_and_adamw():
    torch.manual_seed(0)
    layout = compact_layout(16, 32)
    emb = nn.Embedding(layout.size, 16)
    head = nn.Linear(16, 3)
    ids = init_number_rows(emb, layout)
    assert torch.equal(ids, frozen_row_ids(layout)) and torch.equal(frozen_rows(emb), ids)
    before = emb.weight.detach().clone()
    batch = torch.tensor([[ids[0], ids[5], 20, ids[-1], layout.boa]])
    opt = torch.optim.AdamW([{"params": [emb.weight], "weight_decay": 0.0},
                             {"params": head.parameters(), "weight_decay": 0.1}], lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        head(emb(batch)).square().sum().backward()
        assert emb.weight.grad[ids].abs().max() == 0
        assert emb.weight.grad[20].abs().max() > 0  # trainable rows still learn
        opt.step()
    assert torch.equal(emb.weight[ids], before[ids])
    assert not torch.equal(emb.weight[20], before[20])


def test_freeze_rows_on_plain_embedding():
    emb = nn.Embedding(10, 4)
    freeze_rows(emb, torch.tensor([2, 3]))
    emb(torch.arange(10)).sum().backward()
    assert emb.weight.grad[[2, 3]].abs().max() == 0 and emb.weight.grad[[0, 9]].abs().min() == 1


def test_config_round_trip_and_layout_mismatch():
    cfg = ActionConfig(horizon=4)
    assert ActionConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="bins"):
        ActionTokenizer(ActionConfig(n_xy=100), compact_layout(16, 32))
