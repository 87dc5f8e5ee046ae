"""The Q-network: shapes, dueling head, factorised noise, epsilon-greedy, sizes, weight export."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

from common.config import LearnerConfig, NetworkConfig
from common.network import (
    NoisyLinear,
    boat_window,
    build_network,
    ego_coarse_view,
    epsilon_at,
    flops_per_forward,
    load_arrays,
    noise_off,
    parameter_count,
    scaled_noise,
    state_to_arrays,
)

LAKE = (4, 58, 38)
SMALL = (4, 12, 10)


def _obs(batch: int, shape: tuple[int, int, int], seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, *shape, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("kind", ["paper", "compact", "ego"])
@pytest.mark.parametrize("shape", [LAKE, SMALL])
def test_q_has_one_value_per_heading(kind: str, shape: tuple[int, int, int]) -> None:
    net = build_network(NetworkConfig(kind=kind), shape)
    q = net(_obs(3, shape))
    assert q.shape == (3, 8) and q.dtype == torch.float32
    assert torch.isfinite(q).all()


def test_flatten_sizes_match_the_documented_architecture() -> None:
    assert build_network(NetworkConfig(kind="paper"), LAKE).flat_features == 16 * 52 * 32
    assert build_network(NetworkConfig(kind="compact"), LAKE).flat_features == 16 * 15 * 10


@pytest.mark.parametrize("kind", ["paper", "compact", "ego"])
def test_dueling_q_averages_to_value_and_centres_advantage(kind: str) -> None:
    net = build_network(NetworkConfig(kind=kind), SMALL)
    net.reset_noise()
    obs = _obs(5, SMALL)
    with torch.no_grad():
        q = net(obs)
        value, advantage = net.streams(*net.inputs(obs))
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), value)
    torch.testing.assert_close(q - value, advantage - advantage.mean(dim=1, keepdim=True))


@pytest.mark.parametrize("kind", ["paper", "compact", "ego"])
def test_distributional_head_gives_quantiles_whose_mean_is_q(kind: str) -> None:
    net = build_network(NetworkConfig(kind=kind, quantiles=7), SMALL)
    net.reset_noise()
    obs = _obs(5, SMALL)
    with torch.no_grad():
        z = net.quantile_values(*net.inputs(obs))
        q = net(obs)
        value, advantage = net.streams(*net.inputs(obs))
    assert z.shape == (5, 8, 7) and q.shape == (5, 8)
    torch.testing.assert_close(q, z.mean(dim=2))
    # the dueling rule per quantile: V_j + A_j - mean_a A_j, the streams read heading-major
    value, advantage = value.reshape(5, 1, 7), advantage.reshape(5, 8, 7)
    torch.testing.assert_close(z, value + advantage - advantage.mean(dim=1, keepdim=True))
    assert not torch.allclose(z[..., 0], z[..., -1])  # the quantiles are separate outputs
    with pytest.raises(ValueError, match="quantiles"):  # an expected-value head has none
        build_network(NetworkConfig(kind=kind), SMALL).quantile_values(*net.inputs(obs))


def test_noise_changes_output_only_when_resampled() -> None:
    net = build_network(NetworkConfig(kind="compact"), SMALL)
    obs = _obs(4, SMALL)
    with torch.no_grad():
        net.reset_noise()
        first, again = net(obs), net(obs)
        net.reset_noise()
        resampled = net(obs)
    assert torch.equal(first, again)
    assert not torch.allclose(first, resampled)


def test_noise_off_uses_mean_weights_and_restores_noise() -> None:
    net = build_network(NetworkConfig(kind="compact"), SMALL)
    obs = _obs(4, SMALL)
    with torch.no_grad():
        net.reset_noise()
        noisy = net(obs)
        with noise_off(net):
            mean_a = net(obs)
            net.reset_noise()
            mean_b = net(obs)
        after = net(obs)
        net.eval()  # eval mode also means mean weights
        mean_eval = net(obs)
        net.train()
    assert torch.equal(mean_a, mean_b) and torch.equal(mean_a, mean_eval)
    assert not torch.allclose(mean_a, noisy)
    assert not torch.allclose(after, mean_a)  # noise is back on (with the sample drawn inside the block)


def test_noisy_sigma_starts_at_sigma0_over_sqrt_fan_in() -> None:
    layer = NoisyLinear(100, 7, sigma0=0.5)
    assert torch.allclose(layer.weight_sigma, torch.full((7, 100), 0.5 / math.sqrt(100)))
    assert torch.allclose(layer.bias_sigma, torch.full((7,), 0.05))
    assert layer.weight_mu.abs().max() <= 1 / math.sqrt(100)
    net = build_network(NetworkConfig(kind="compact", sigma0=0.3, noise_in="all"), SMALL)
    first = net.trunk[0]
    assert isinstance(first, NoisyLinear)
    assert torch.allclose(first.weight_sigma, torch.full_like(first.weight_sigma, 0.3 / math.sqrt(144)))


def test_scaled_noise_is_signed_square_root() -> None:
    x = torch.tensor([4.0, -9.0, 0.0, 0.25])
    assert torch.equal(scaled_noise(x), torch.tensor([2.0, -3.0, 0.0, 0.5]))


def test_noise_is_factorised_outer_product() -> None:
    layer = NoisyLinear(6, 3)
    layer.reset_noise(torch.Generator().manual_seed(7))
    draws = torch.Generator().manual_seed(7)
    eps_in = scaled_noise(torch.randn(6, generator=draws))
    eps_out = scaled_noise(torch.randn(3, generator=draws))
    with torch.no_grad():
        bias = layer(torch.zeros(1, 6))[0]
        weight = (layer(torch.eye(6)) - bias).T  # (out, in): column j is the response to unit input j
    torch.testing.assert_close(bias, layer.bias_mu + layer.bias_sigma * eps_out)
    torch.testing.assert_close(weight, layer.weight_mu + layer.weight_sigma * torch.outer(eps_out, eps_in))


def test_small_and_large_batches_apply_the_same_noisy_weight() -> None:
    layer = NoisyLinear(50, 9)
    layer.reset_noise()
    x = torch.randn(40, 50)  # 40 rows: the formed-weight path; 8 rows: the factored path
    with torch.no_grad():
        torch.testing.assert_close(layer(x)[:8], layer(x[:8]))
        weight = layer.weight_mu + layer.weight_sigma * torch.outer(layer.eps_out, layer.eps_in)
        torch.testing.assert_close(layer(x), x @ weight.T + layer.bias_mu + layer.bias_sigma * layer.eps_out)


def test_plain_network_has_no_noisy_layers_and_is_deterministic() -> None:
    net = build_network(NetworkConfig(kind="paper", noisy=False), SMALL)
    assert not any(isinstance(m, NoisyLinear) for m in net.modules())
    obs = _obs(2, SMALL)
    with torch.no_grad():
        before = net(obs)
        net.reset_noise()
        assert torch.equal(before, net(obs))


# which named layers each ``noise_in`` makes noisy, written out by hand from the architecture
NOISY_BY_PLACE = {
    "all": {"surroundings.0", "coarse.0", "trunk.0", "value.0", "value.2", "advantage.0", "advantage.2"},
    "streams": {"value.0", "value.2", "advantage.0", "advantage.2"},
    "output": {"value.2", "advantage.2"},
}


@pytest.mark.parametrize("noise_in", sorted(NOISY_BY_PLACE))
def test_noise_in_puts_noise_only_in_the_layers_it_names(noise_in: str) -> None:
    net = build_network(NetworkConfig(kind="ego", noise_in=noise_in), (4, 16, 14))
    dense = {name: m for name, m in net.named_modules() if isinstance(m, nn.Linear | NoisyLinear)}
    assert set(dense) == NOISY_BY_PLACE["all"]  # the ego network's seven dense layers
    noisy = {name for name, m in dense.items() if isinstance(m, NoisyLinear)}
    assert noisy == NOISY_BY_PLACE[noise_in]
    obs = torch.zeros(3, 4, 16, 14)
    obs[:, 0] = 1.0
    obs[:, 1] = torch.rand(3, 16, 14, generator=torch.Generator().manual_seed(3))
    obs[torch.arange(3), 2, torch.tensor([2, 8, 13]), torch.tensor([1, 7, 12])] = 1.0
    with torch.no_grad():
        net.reset_noise(torch.Generator().manual_seed(1))
        first = net(obs)
        net.reset_noise(torch.Generator().manual_seed(2))
        second = net(obs)
        with noise_off(net):
            mean = net(obs)
    assert not torch.allclose(first, second)  # a noisy policy still explores (positive control)
    # the mean network is the plain layers plus the noisy ones' mu: rebuild it by hand from the weights
    h_near = F.leaky_relu(F.linear(boat_window(obs, 9), *_mean(dense["surroundings.0"])), 0.01)
    h_far = F.leaky_relu(F.linear(ego_coarse_view(obs, 5).reshape(3, -1), *_mean(dense["coarse.0"])), 0.01)
    h = F.leaky_relu(F.linear(torch.cat([h_near, h_far], 1), *_mean(dense["trunk.0"])), 0.01)
    value = F.linear(F.leaky_relu(F.linear(h, *_mean(dense["value.0"])), 0.01), *_mean(dense["value.2"]))
    adv = F.linear(F.leaky_relu(F.linear(h, *_mean(dense["advantage.0"])), 0.01), *_mean(dense["advantage.2"]))
    torch.testing.assert_close(mean, value + adv - adv.mean(1, keepdim=True))


def _mean(layer: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(layer, NoisyLinear):
        return layer.weight_mu, layer.bias_mu
    return layer.weight, layer.bias


def test_noise_in_refuses_an_unknown_place() -> None:
    with pytest.raises(ValueError, match="noise_in"):
        NetworkConfig(noise_in="trunk")
    assert NetworkConfig(noise_in="streams").noise_in == "streams"  # positive control


def test_epsilon_anneals_over_the_first_third() -> None:
    config = LearnerConfig()
    assert epsilon_at(0.0, config) == pytest.approx(1.0)
    assert epsilon_at(0.33 / 2, config) == pytest.approx(0.525)
    assert epsilon_at(0.33, config) == pytest.approx(0.05)
    assert epsilon_at(0.9, config) == pytest.approx(0.05)


class _FixedQ(nn.Module):
    """Q = the same row for every observation; heading 5 is the best."""

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Parameter(torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0, 9.0, 1.0, 0.5]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q.expand(obs.shape[0], -1)


def test_parameter_count_matches_layer_sizes() -> None:
    net = build_network(NetworkConfig(kind="paper", noisy=False), SMALL)
    convs = (4 * 9 + 1) * 64 + (64 * 9 + 1) * 32 + (32 * 9 + 1) * 16
    flat = 16 * 6 * 4
    dense = (flat + 1) * 256 + 2 * 257 * 256 + 2 * 257 * 256 + 257 * 1 + 257 * 8
    assert parameter_count(net) == convs + dense
    noisy = build_network(NetworkConfig(kind="paper", noise_in="all"), SMALL)
    assert parameter_count(noisy) == convs + 2 * dense  # a sigma beside every weight and bias
    outputs = 257 * 1 + 257 * 8  # the value and advantage output layers
    assert parameter_count(build_network(NetworkConfig(kind="paper"), SMALL)) == convs + dense + outputs


def test_flops_count_conv_and_dense_multiply_adds() -> None:
    net = build_network(NetworkConfig(kind="paper"), SMALL)
    convs = 10 * 8 * 64 * 4 * 9 + 8 * 6 * 32 * 64 * 9 + 6 * 4 * 16 * 32 * 9
    dense = 384 * 256 + 2 * 256 * 256 + 2 * 256 * 256 + 256 + 256 * 8
    assert flops_per_forward(net, SMALL) == convs + dense
    compact = build_network(NetworkConfig(kind="compact"), LAKE)
    paper = build_network(NetworkConfig(kind="paper"), LAKE)
    assert flops_per_forward(compact, LAKE) < flops_per_forward(paper, LAKE) / 10


def test_weights_round_trip_through_arrays() -> None:
    source = build_network(NetworkConfig(kind="compact", noise_in="all"), SMALL)
    arrays = state_to_arrays(source, dtype=np.float32)
    assert not any("eps" in name for name in arrays)  # noise samples are not shipped
    assert state_to_arrays(source)["trunk.0.weight_mu"].dtype == np.float16
    copy = build_network(NetworkConfig(kind="compact", noise_in="all"), SMALL)
    load_arrays(copy, arrays)
    obs = _obs(3, SMALL)
    with torch.no_grad(), noise_off(source), noise_off(copy):
        assert torch.equal(source(obs), copy(obs))


def test_load_arrays_names_missing_extra_and_misshapen_keys() -> None:
    net = build_network(NetworkConfig(kind="compact"), SMALL)
    arrays = state_to_arrays(net)
    missing = dict(arrays)
    del missing["value.2.bias_mu"]
    with pytest.raises(ValueError, match="value.2.bias_mu"):
        load_arrays(net, missing)
    with pytest.raises(ValueError, match="surplus"):
        load_arrays(net, {**arrays, "surplus": np.zeros(3)})
    wrong = {**arrays, "features.0.weight": np.zeros((16, 4, 5, 5), np.float16)}
    with pytest.raises(ValueError, match=r"features\.0\.weight.*\(16, 4, 5, 5\).*\(16, 4, 3, 3\)"):
        load_arrays(net, wrong)


# "meta" (tensors without storage, on every machine) is a device other than the default that CPU-only CI has:
# a build that ignored its device argument would leave the network on the CPU, and fail there
DEVICES = ["cpu", "meta"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
def test_network_runs_on_the_device_it_is_built_for(device: str) -> None:
    net = build_network(NetworkConfig(kind="compact"), LAKE, device=device)
    assert {t.device.type for t in [*net.parameters(), *net.buffers()]} == {device}
    net.reset_noise()  # the noise is drawn on the network's device
    assert {b.device.type for b in net.buffers()} == {device}
    q = net(_obs(4, LAKE).to(device))
    assert q.device.type == device and q.shape == (4, 8)


def test_boat_window_is_centred_on_the_own_cell_and_reads_land_off_the_map() -> None:
    from common.network import boat_window

    obs = torch.zeros(2, 4, 12, 10)
    obs[:, 1] = torch.arange(120.0).reshape(12, 10)
    obs[0, 2, 6, 5] = 1
    obs[1, 2, 0, 0] = 1
    w = boat_window(obs, 5).reshape(2, 4, 5, 5)
    assert torch.equal(w[0, 1], obs[0, 1, 4:9, 3:8])
    assert w[1, 1, :2].abs().sum() == 0 and w[1, 1, :, :2].abs().sum() == 0 and w[1, 2, 2, 2] == 1


def ego_view_reference(obs: torch.Tensor, block: int, reach: int = 0) -> torch.Tensor:
    """The coarse egocentric view by loops: the mean of each block x block square (off-map cells 0), as far as
    the map reaches (``reach`` 0) or ``reach`` blocks every way."""
    batch, channels, height, width = obs.shape
    rows_half, cols_half = -(-(height - 1) // block), -(-(width - 1) // block)
    if reach:
        rows_half = cols_half = reach
    out = torch.zeros(batch, channels, 2 * rows_half + 1, 2 * cols_half + 1)
    for b in range(batch):
        own = int(obs[b, 2].reshape(-1).argmax())
        r0, c0 = own // width, own % width
        for i in range(-rows_half, rows_half + 1):
            for j in range(-cols_half, cols_half + 1):
                total = torch.zeros(channels)
                for dr in range(-(block // 2), block // 2 + 1):
                    for dc in range(-(block // 2), block // 2 + 1):
                        r, c = r0 + i * block + dr, c0 + j * block + dc
                        if 0 <= r < height and 0 <= c < width:
                            total += obs[b, :, r, c]
                out[b, :, i + rows_half, j + cols_half] = total / block**2
    return out


@pytest.mark.parametrize(("block", "reach"), [(3, 0), (5, 0), (3, 2), (5, 4)])
def test_ego_coarse_view_matches_block_means_around_the_boat(block: int, reach: int) -> None:
    """As far as the map reaches, and with a fixed reach shorter (3 blocks of 3 on a 13-row map) or longer
    (4 of 5) than the map's."""
    from common.network import ego_coarse_view

    obs = _obs(4, (4, 13, 9), seed=block)
    obs[:, 2] = 0
    for b, (r, c) in enumerate([(0, 0), (6, 4), (12, 8), (3, 7)]):
        obs[b, 2, r, c] = 1
    view = ego_coarse_view(obs, block, reach)
    torch.testing.assert_close(view, ego_view_reference(obs, block, reach))
    if reach:
        assert view.shape[2:] == (2 * reach + 1, 2 * reach + 1)


def boat_window_reference(obs: torch.Tensor, size: int) -> torch.Tensor:
    """The window around the observing boat by loops (off-map cells 0), flattened channel-major."""
    batch, channels, height, width = obs.shape
    out = torch.zeros(batch, channels, size, size)
    for b in range(batch):
        own = int(obs[b, 2].reshape(-1).argmax())
        r0, c0 = own // width, own % width
        for dr in range(size):
            for dc in range(size):
                r, c = r0 - size // 2 + dr, c0 - size // 2 + dc
                if 0 <= r < height and 0 <= c < width:
                    out[b, :, dr, dc] = obs[b, :, r, c]
    return out.reshape(batch, -1)


@pytest.mark.parametrize(("shape", "window", "block", "seed", "reach"),
                         [((13, 9), 5, 3, 0, 0), ((58, 38), 9, 5, 1, 0), ((20, 31), 9, 5, 2, 0), ((7, 7), 3, 5, 3, 0),
                          ((58, 38), 9, 5, 4, 12), ((20, 31), 9, 5, 5, 2)])
def test_ego_views_from_compact_observations_equal_the_views_of_the_full_maps(
        shape: tuple[int, int], window: int, block: int, seed: int, reach: int) -> None:
    """``build_ego_views`` (the learner's path) against loops over the full maps, on a random lake with boats
    on its edges, boats sharing a cell (the observer's too) and random uncertainty."""
    from common.lake.obs import LakeGeometry, build_ego_views, build_observations

    rng = np.random.default_rng(seed)
    nav = (rng.random(shape) < 0.7).astype(np.uint8)
    geometry = LakeGeometry.from_map(nav)
    n, boats = 12, 4
    cells = np.stack([rng.integers(0, shape[0], (n, boats)), rng.integers(0, shape[1], (n, boats))], -1)
    cells[0] = [0, 0]  # every boat in the corner: the observer's own cell holds the others too
    cells[1, :, 0] = shape[0] - 1  # the bottom edge
    cells[2, 1:] = cells[2, 0]
    uncertainty = rng.random((n, geometry.n_water)).astype(np.float16)
    agent = rng.integers(0, boats, n)
    near, far = build_ego_views(geometry, uncertainty, cells.astype(np.int16), agent, window, block, reach)
    obs = torch.from_numpy(build_observations(geometry, uncertainty, cells, agent))
    torch.testing.assert_close(torch.from_numpy(near), boat_window_reference(obs, window), rtol=0, atol=1e-6)
    torch.testing.assert_close(torch.from_numpy(far), ego_view_reference(obs, block, reach).reshape(n, -1),
                               rtol=0, atol=1e-6)
    assert far[:, 3 * far.shape[1] // 4:].max() > 0  # the other boats' channel is not empty


def test_ego_views_refuse_bad_compact_observations_by_field() -> None:
    from common.lake.obs import LakeGeometry, build_ego_views

    geometry = LakeGeometry.from_map(np.ones((6, 5), np.uint8))
    good = (np.zeros((2, 30), np.float32), np.zeros((2, 3, 2), np.int16), np.zeros(2, np.int16))
    assert build_ego_views(geometry, *good, 3, 3)[0].shape == (2, 36)  # positive control
    with pytest.raises(ValueError, match="uncertainty"):
        build_ego_views(geometry, np.zeros((2, 29)), *good[1:], 3, 3)
    with pytest.raises(ValueError, match="cells"):
        build_ego_views(geometry, good[0], np.full((2, 3, 2), 6, np.int16), good[2], 3, 3)
    with pytest.raises(ValueError, match="agent"):
        build_ego_views(geometry, *good[:2], np.full(2, 3, np.int16), 3, 3)
    with pytest.raises(ValueError, match="odd"):
        build_ego_views(geometry, *good, 4, 3)


def test_ego_network_sees_the_same_scene_the_same_wherever_it_is() -> None:
    """Translate a scene (land, uncertainty, the boat and another boat) across an all-land map: Q is the same;
    change one cell near the boat: Q changes (so the first check is not vacuous)."""
    net = build_network(NetworkConfig(kind="ego"), (4, 40, 30))
    net.set_noise(False)
    scene = _obs(1, (4, 9, 8), seed=4)[0]
    scene[2] = 0
    scene[2, 4, 3] = 1
    scene[3] = 0
    scene[3, 1, 6] = 1

    def placed(r: int, c: int, poke: bool = False) -> torch.Tensor:
        obs = torch.zeros(1, 4, 40, 30)
        obs[0, :, r : r + 9, c : c + 8] = scene
        if poke:
            obs[0, 1, r + 4, c + 4] += 0.5
        return obs

    with torch.no_grad():
        q = net(placed(12, 10))
        torch.testing.assert_close(net(placed(27, 3)), q)
        assert not torch.allclose(net(placed(12, 10, poke=True)), q)


def test_ego_network_is_the_documented_size() -> None:
    net = build_network(NetworkConfig(kind="ego"), LAKE)
    # window 4 x 9 x 9 and coarse view 4 x 25 x 17 (58 x 38 lake, blocks of 5), each to 256, then 512 -> 256
    assert net.flat_features == 4 * 25 * 17
    assert flops_per_forward(net, LAKE) == (4 * 81 + 4 * 25 * 17 + 512) * 256 + 2 * 256 * 256 + 256 * 9


@pytest.mark.parametrize(("window", "block"), [(21, 5), (9, 3)])
def test_ego_network_reads_the_views_its_config_names(window: int, block: int) -> None:
    """``network.ego_window`` / ``ego_block`` reach the layers: the network's inputs (from full maps and from
    compact observations) equal the loops' window and block means at those sizes, and the dense layers are
    sized for them; the defaults' 9 / 5 views are another input (so the check is not vacuous)."""
    from common.lake.obs import LakeGeometry, build_observations

    rng = np.random.default_rng(window + block)
    geometry = LakeGeometry.from_map((rng.random((30, 22)) < 0.8).astype(np.uint8))
    n, boats = 6, 3
    cells = np.stack([rng.integers(0, 30, (n, boats)), rng.integers(0, 22, (n, boats))], -1).astype(np.int16)
    uncertainty = rng.random((n, geometry.n_water)).astype(np.float16)
    agent = rng.integers(0, boats, n)
    obs = torch.from_numpy(build_observations(geometry, uncertainty, cells, agent))
    net = build_network(NetworkConfig(kind="ego", ego_window=window, ego_block=block), (4, 30, 22))
    near, far = net.inputs(obs)
    torch.testing.assert_close(near, boat_window_reference(obs, window), rtol=0, atol=1e-6)
    torch.testing.assert_close(far, ego_view_reference(obs, block).reshape(n, -1), rtol=0, atol=1e-5)
    near_c, far_c = net.inputs_from_compact(geometry, uncertainty, cells, agent)
    torch.testing.assert_close(near_c, near, rtol=0, atol=1e-5)
    torch.testing.assert_close(far_c, far, rtol=0, atol=1e-5)
    assert net.surroundings[0].in_features == 4 * window**2 and net.coarse[0].in_features == far.shape[1]
    default = build_network(NetworkConfig(kind="ego"), (4, 30, 22)).inputs(obs)
    assert (default[0].shape[1], default[1].shape[1]) != (near.shape[1], far.shape[1])
    with torch.no_grad():
        assert net(obs).shape == (n, 8)


@pytest.mark.parametrize(("field", "value"), [("ego_window", 8), ("ego_block", 0), ("ego_window", 9.0)])
def test_ego_view_sizes_must_be_odd_integers(field: str, value: object) -> None:
    assert NetworkConfig(ego_window=21, ego_block=3).ego_window == 21  # positive control
    with pytest.raises(ValueError, match=field):
        NetworkConfig(**{field: value})
