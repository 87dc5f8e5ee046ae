"""A policy for any lake: the procedural lakes, the fixed coarse view, the widened specialist, drawn missions and
the general trainer's pool."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy import ndimage


def test_generated_lakes_are_valid_maps_deterministic_and_varied() -> None:
    """Every seed gives one 8-connected water region with a land border and enough water; the same seed gives
    the same lake; over 30 seeds there are islands (land enclosed by water) and narrow arms (water cells with
    at most two water neighbours of their four)."""
    from common.lake.generator import MIN_WATER, generate_lake
    from common.lake.maps import validate_map

    islands = arms = 0
    shapes = set()
    for seed in range(30):
        water = generate_lake(seed)
        validate_map(water, name=f"generated:{seed}")  # one region, binary
        assert water.sum() >= MIN_WATER
        assert not (water[0].any() or water[-1].any() or water[:, 0].any() or water[:, -1].any())
        shapes.add(water.shape)
        filled = ndimage.binary_fill_holes(water)
        islands += bool((filled & ~water.astype(bool)).any())
        padded = np.pad(water, 1)
        four = padded[:-2, 1:-1] + padded[2:, 1:-1] + padded[1:-1, :-2] + padded[1:-1, 2:]
        arms += bool(((water == 1) & (four <= 2)).sum() >= 4)
    assert np.array_equal(generate_lake(7), generate_lake(7))
    assert not np.array_equal(generate_lake(7), generate_lake(8))
    assert len(shapes) >= 10 and islands >= 5 and arms >= 5, (len(shapes), islands, arms)


def test_generated_and_heldout_lakes_load_by_name_and_bad_names_are_refused() -> None:
    from common.lake.generator import HELDOUT_SEEDS, generate_lake, heldout_maps
    from common.lake.maps import load_map

    assert np.array_equal(load_map("generated:12"), generate_lake(12))
    files = heldout_maps()
    assert len(files) == len(HELDOUT_SEEDS) == 8
    for k, path in enumerate(files):
        lake = load_map(f"heldout-{k}")
        assert np.array_equal(lake, load_map(str(path)))
        assert lake.sum() >= 200
    with pytest.raises(ValueError, match="generated:SEED"):
        load_map("generated:twelve")
    with pytest.raises(ValueError, match="seed"):
        generate_lake(-1)


def _obs(shape: tuple[int, int], n: int, seed: int) -> torch.Tensor:
    """Random observations on a random lake: nav, uncertainty, one own cell, other boats."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 4, *shape), dtype=np.float32)
    nav = (rng.random(shape) < 0.7).astype(np.float32)
    for b in range(n):
        obs[b, 0] = nav
        obs[b, 1] = rng.random(shape) * nav
        r, c = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        obs[b, 2, r, c] = 1
        for _ in range(3):
            obs[b, 3, rng.integers(0, shape[0]), rng.integers(0, shape[1])] += 1
    return torch.from_numpy(obs)


def test_a_widened_specialist_computes_what_it_did_on_its_map_and_acts_on_any_other() -> None:
    """The oracle is the specialist itself on its own map; the widened one must give the same Q there (its new
    blocks are off the map), and take observations of other sizes (positive control: the specialist cannot)."""
    from common.config import NetworkConfig
    from common.network import build_network, widen_coarse_view

    config = NetworkConfig(hidden=32)
    shape = (4, 58, 38)
    torch.manual_seed(0)
    specialist = build_network(config, shape)
    specialist.set_noise(False)
    wide_config = dataclasses.replace(config, ego_reach=12)
    weights = widen_coarse_view(specialist.state_dict(), config, shape, 12)
    wide = build_network(wide_config, shape)
    wide.load_state_dict(weights)
    wide.set_noise(False)
    obs = _obs((58, 38), 16, seed=1)
    torch.testing.assert_close(wide(obs), specialist(obs), rtol=1e-5, atol=1e-5)
    other = build_network(wide_config, (4, 30, 61))  # the same layers fit another lake
    other.load_state_dict(weights)
    assert other(_obs((30, 61), 3, seed=2)).shape == (3, 8)
    with pytest.raises(RuntimeError):
        specialist(_obs((30, 61), 3, seed=2))
    with pytest.raises(ValueError, match="reach"):
        widen_coarse_view(specialist.state_dict(), config, shape, 8)  # would cut the trained view (12 rows)
    with pytest.raises(ValueError, match="widens"):
        widen_coarse_view(weights, wide_config, shape, 12)


def test_drawn_missions_start_on_distinct_water_cells_with_the_budget_asked() -> None:
    from common.lake.maps import default_budget, load_map
    from evaluation.scenarios import draw_missions

    nav = load_map("heldout-4")
    drawn = draw_missions("heldout-4", 6, 5, seed=3)
    assert len(drawn.scenarios) == 5 and drawn.n_agents == 6
    for mission in drawn.scenarios:
        cells = [tuple(c) for c in mission.start]
        assert len(set(cells)) == 6 and all(nav[r, c] == 1 for r, c in cells)
    assert drawn.settings().distance_budget == pytest.approx(default_budget(nav), abs=0.05)
    assert draw_missions("heldout-4", 6, 5, seed=3) == drawn  # the seed fixes them
    assert draw_missions("heldout-4", 2, 5, seed=3, budget="75").settings().distance_budget == 75.0
    with pytest.raises(ValueError, match="no georeference"):
        draw_missions("heldout-4", 2, 1, seed=0, budget="500m")
    with pytest.raises(ValueError, match="budget"):
        draw_missions("heldout-4", 2, 1, seed=0, budget="far")
    with pytest.raises(ValueError, match="agents"):
        draw_missions("heldout-4", 0, 1, seed=0)


def test_the_general_trainer_keeps_its_anchor_rotates_the_rest_and_learns_from_every_table(tmp_path) -> None:
    """A short run: the anchor (Ypacaraí, 4 boats) stays first, drawn tasks come and go, every update samples a
    table of its own lake, and a specialist's start acts on the anchor exactly as the specialist."""
    from common.config import EnvSettings, TrainConfig, load_config
    from common.network import noise_off
    from common.policy_file import load_policy
    from deploy.general import ANCHOR, GeneralSettings, GeneralTrainer
    from evaluation.policies import NetworkPolicy, resolve_policy_path

    config = load_config(TrainConfig, None, {"replay.capacity": 20_000, "replay.min_fill": 64, "episodes": 12,
                                             "keep_every_minutes": 0.0, "checkpoint_every_episodes": 1000})
    # short missions (10 cells on the anchor, a tenth of the default elsewhere) keep it to seconds
    settings = GeneralSettings(pool=3, lakes_per_task=1, agents=(1, 3), rotate_every=2, budget_range=(0.1, 0.15),
                               anchor=(ANCHOR[0], ANCHOR[1], 10.0))
    trainer = GeneralTrainer(config, tmp_path / "run", settings, init="drl:pretrained")
    first = [t.name for t in trainer.tasks]
    # the specialist's Q on the anchor, through its own file: the widened start must match it
    specialist = NetworkPolicy(resolve_policy_path("pretrained"), EnvSettings())
    obs, _ = trainer.tasks[0].lakes.reset(seed=0)
    x = torch.as_tensor(obs[0], dtype=torch.float32)
    with torch.no_grad(), noise_off(trainer.learner.online) as online:
        torch.testing.assert_close(online(x), specialist.network(x), rtol=1e-5, atol=1e-5)
    result = trainer.run(max_seconds=120)
    assert result["episodes"] >= 12 and result["updates"] > 0
    assert trainer.tasks[0].name == f"{ANCHOR[0]} x{ANCHOR[1]} budget 10"
    assert len(trainer.tasks) == 3 and result["lakes_seen"] > 3
    assert [t.name for t in trainer.tasks][1:] != first[1:]
    sampled = trainer.updates_by_task
    assert sum(sampled.values()) == result["updates"] and len(sampled) >= 2 and first[0] in sampled
    assert load_policy(result["checkpoint"])["network_config"]["ego_reach"] == settings.reach
