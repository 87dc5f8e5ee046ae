"""The Q-network: the (4, H, W) observation through noisy dense layers and a dueling head.

Three variants, chosen by ``NetworkConfig.kind``:

``ego`` (the default)
    The lake as seen from the observing boat, in two views centred on its cell (found as the largest entry
    of its one-hot channel, as for ``compact``'s window): the ``ego_window`` x ``ego_window`` (9 x 9) window of
    all four channels at full resolution (``boat_window``), and a coarse view of the whole lake: the means of
    ``ego_block`` x ``ego_block`` (5 x 5) blocks of every channel, one block every 5 cells in each direction,
    as far as the map can reach from anywhere (58x38 lake: 25 x 17 blocks; ``ego_coarse_view``, from an
    integral image). Each view goes through its own noisy dense layer of ``hidden`` units, the two are
    concatenated into one more (512 -> 256), then the dueling head. No convolution: both views are already
    small, and being centred on the boat they read the same wherever it is (unvisited water two blocks to the
    north-east is one input pattern anywhere on the lake), which the strided and valid convolutions of the
    other two, over absolute positions, must learn cell by cell; under the same settings it learns sooner
    than ``compact``, hence the default.

``paper`` (Fig. 9 of the paper)
    Three 3x3 convolutions of 64, 32 and 16 filters, stride 1, no padding ("valid": every lake map has a
    land border, and a 3-layer stack of valid convolutions still sees every input cell), so a 58x38 map
    flattens to 16 x 52 x 32 = 26,624 features. Then three dense layers of ``hidden`` (256) units, and the
    dueling head: a value stream (256 -> 1) and an advantage stream (256 -> 8), each with its own hidden
    layer of 256 units (the two lone ``[256]`` boxes of Fig. 9). We follow the figure, not the public code
    (which puts a 1024-wide plain linear layer after the flatten).

``compact`` (for CPU-only runs)
    The first two convolutions have stride 2 and padding 1 (58x38 -> 29x19 -> 15x10) and the channels are
    16, 32, 16, so the flatten is 16 x 15 x 10 = 2,400 features; one 3x3 feature cell covers 4x4 lake cells,
    and the boats' one-hot channels still land on distinct taps of the strided kernels, so a boat's cell is
    recoverable. Then one shared dense layer and the same dueling head (hidden layer per stream).
    Beside the strided view, the observing boat's surroundings: the ``SURROUNDINGS`` x ``SURROUNDINGS``
    (7 x 7) window of all four channels centred on its own cell (``boat_window``), through one dense layer
    of ``hidden`` units whose output is added to the shared layer's. What a heading earns next depends
    mostly on the cells around the boat; seen through the strided path alone, the network must learn that
    separately for every cell of the lake, seen in the window it is the same pattern wherever the boat is
    (on ``tests/test_learning.py``'s small lake the network learns to a lower final uncertainty with the
    window than without).

Sizes on the 58x38 lake (noisy layers count mu and sigma; ``noisy=False`` halves the dense part):

    kind      flatten   parameters (noisy / plain)   multiply-adds per observation
    paper      26,624   14,188,418 / 7,106,937        53.2 M
    compact     2,400    1,607,826 /   808,841         2.50 M  (the boat window: 100,864 / 50,432; 50 k)
    ego         1,700    1,567,762 /   783,881         0.78 M  (``flatten``: the coarse view, 4 x 25 x 17)

``lakefleet bench agent`` measures each kind's batch-64 double-DQN update and a fleet step's forward (batch 4,
fresh noise) on one thread, and how much of one thread's matrix-product rate they reach (docs/benchmarks.md):
``paper`` costs more than ``compact`` about as its multiply-adds say, while ``ego``, with the fewest, is
bound by overhead rather than arithmetic. The layers read ``inputs(obs)``, everything computed from the observation
that holds no parameter (``ego``: its two views; ``compact``: the map and the boat window), so an update
computes them once per state for both networks; the learner builds ``ego``'s straight from a sampled batch's
compact transitions (``inputs_from_compact``, ``common.lake.obs.build_ego_views``) instead of the full maps,
which makes more updates a second (docs/experiments/2026-12-21-faster-learner.md; ``lakefleet bench agent``
reports this path as ``batch_updates_per_s``). The boat window adds a small share to a compact update and
to a forward.

Every activation is a Leaky-ReLU. The dueling head combines the streams as ``Q = V + A - mean_a(A)``.
With ``quantiles`` N > 0 the head is distributional (QR-DQN): each stream has N outputs per heading, the same
rule combines them quantile by quantile (``quantile_values``: ``(B, 8, N)``), and ``forward`` / ``q_values``
return their mean, so whoever acts on Q (actors, evaluation) is unchanged.

Noise (``NetworkConfig.noisy``): with ``noise_in="output"`` (the default) the dueling head's two output
layers are ``NoisyLinear`` with factorised Gaussian noise (Fortunato et al. 2018) and the other dense layers
plain ``nn.Linear``; ``"streams"`` adds the streams' hidden layers, ``"all"`` makes every dense layer noisy
(the paper's). The noise sample is kept
until ``reset_noise()`` draws a new one; callers resample it before each action selection and each update.
``net.set_noise(False)`` (or the ``noise_off(net)`` context, or ``net.eval()``) acts with the mean weights,
for greedy evaluation. With ``noisy=False`` the dense layers are plain ``nn.Linear`` and exploration is
epsilon-greedy (``epsilon_at``; the actor explores: ``actors.actor.FleetActor``).

Broadcasting weights: ``state_to_arrays`` / ``load_arrays`` turn the network's state into named numpy arrays
(float16 by default) and back; the noise samples are not part of the state.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.config import NOISY_PLACES, LearnerConfig, NetworkConfig
from common.lake.fleet import N_HEADINGS as N_ACTIONS
from common.lake.obs import CH_OWN, LakeGeometry, build_ego_views, build_observations, ego_reach_of

SURROUNDINGS = 7  # compact: side of the window around the observing boat, cells (odd: the boat is its centre)
SMALL_BATCH = 32  # below this many rows a noisy layer applies its noise without forming the noisy weight


def quantile_levels(n: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """The levels ``(n,)`` a distributional head's outputs estimate: the midpoints ``(2 j + 1) / (2 n)``."""
    return (2 * torch.arange(n, device=device, dtype=torch.float32) + 1) / (2 * n)


def scaled_noise(x: torch.Tensor) -> torch.Tensor:
    """The factorised-noise transform ``f(x) = sign(x) sqrt(|x|)``."""
    return x.sign() * x.abs().sqrt()


class NoisyLinear(nn.Module):
    """``y = (mu_w + sigma_w * eps_w) x + mu_b + sigma_b * eps_b`` with factorised noise.

    ``eps_w = f(eps_out) f(eps_in)^T`` (an ``(out, in)`` outer product) and ``eps_b = f(eps_out)``, with
    ``eps_in ~ N(0, I_in)``, ``eps_out ~ N(0, I_out)``. Initialisation: ``mu ~ U(-1/sqrt(in), 1/sqrt(in))``
    and ``sigma = sigma0 / sqrt(in)``. The noise vectors are non-persistent buffers (not in ``state_dict``).
    """

    def __init__(self, in_features: int, out_features: int, sigma0: float = 0.5) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.sigma0 = sigma0
        self.noise_enabled = True
        self.weight_mu = nn.Parameter(torch.empty(out_features, in_features))
        self.weight_sigma = nn.Parameter(torch.empty(out_features, in_features))
        self.bias_mu = nn.Parameter(torch.empty(out_features))
        self.bias_sigma = nn.Parameter(torch.empty(out_features))
        self.register_buffer("eps_in", torch.zeros(in_features), persistent=False)
        self.register_buffer("eps_out", torch.zeros(out_features), persistent=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_features)
        nn.init.uniform_(self.weight_mu, -bound, bound)
        nn.init.uniform_(self.bias_mu, -bound, bound)
        nn.init.constant_(self.weight_sigma, self.sigma0 / math.sqrt(self.in_features))
        nn.init.constant_(self.bias_sigma, self.sigma0 / math.sqrt(self.in_features))

    @torch.no_grad()
    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Draw new ``f(eps_in)`` and ``f(eps_out)``."""
        device = self.eps_in.device
        self.eps_in.copy_(scaled_noise(torch.randn(self.in_features, generator=generator, device=device)))
        self.eps_out.copy_(scaled_noise(torch.randn(self.out_features, generator=generator, device=device)))

    @property
    def noisy(self) -> bool:
        return self.noise_enabled and self.training

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: ``(B, in)`` -> ``(B, out)``."""
        if not self.noisy:
            return F.linear(x, self.weight_mu, self.bias_mu)
        bias = torch.addcmul(self.bias_mu, self.bias_sigma, self.eps_out)  # mu_b + sigma_b * eps_out
        if x.shape[0] < SMALL_BATCH:
            # Acting: (mu_w + sigma_w * eps_out eps_in^T) x = mu_w x + eps_out * (sigma_w (eps_in * x)), with
            # no (out, in) temporary, which at a few rows costs more than the products (the paper net's
            # 26,624 x 256 layer most of all).
            noise = F.linear(x * self.eps_in, self.weight_sigma) * self.eps_out
            return F.linear(x, self.weight_mu, bias) + noise
        # Learning: forming the noisy weight once is cheaper than the second matmul (forward and backward).
        weight = torch.addcmul(self.weight_mu, self.weight_sigma, torch.outer(self.eps_out, self.eps_in))
        return F.linear(x, weight, bias)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, sigma0={self.sigma0}"


def boat_window(obs: torch.Tensor, size: int) -> torch.Tensor:
    """The ``size x size`` window (``size`` odd) of every channel centred on the observing boat's cell.

    obs ``(B, C, H, W)`` -> ``(B, C * size * size)``. The boat's cell is the largest entry of its one-hot
    channel (``CH_OWN``); cells off the map read 0 (land, no uncertainty, no boat), as the land border does.
    """
    batch, channels, height, width = obs.shape
    half = size // 2
    padded_width = width + 2 * half
    own = obs[:, CH_OWN].reshape(batch, -1).argmax(dim=1)  # the boat's flat cell index
    # in the padded map, the window's top-left cell has the boat's (row, col); one gather reads the window
    top_left = (own // width) * padded_width + own % width
    steps = torch.arange(size, device=obs.device)
    offsets = (steps[:, None] * padded_width + steps[None, :]).reshape(-1)  # (size * size,)
    index = (top_left[:, None] + offsets)[:, None, :].expand(batch, channels, size * size)
    padded = F.pad(obs, (half, half, half, half)).reshape(batch, channels, -1)
    window = torch.gather(padded, 2, index)  # (B, C, size * size)
    return window.reshape(batch, -1)


def ego_coarse_view(obs: torch.Tensor, block: int, reach: int = 0) -> torch.Tensor:
    """The whole lake as seen from the observing boat, coarsely: ``block x block`` means of every channel,
    centred on the cells ``own + block * (i, j)``, for every ``(i, j)`` that can reach the map from anywhere
    (``reach`` 0), or for ``|i|, |j| <= reach``.

    obs ``(B, C, H, W)`` -> ``(B, C, 2 R + 1, 2 Q + 1)`` with ``R = ceil((H - 1) / block)``,
    ``Q = ceil((W - 1) / block)`` (or ``R = Q = reach``); the parts of a block off the map count as 0. The boat
    is always the centre block, so a pattern (unvisited water to the north-east, a boat two blocks south) reads
    the same wherever the boat is. Computed from an integral image: four gathers per block, whatever its size.
    """
    batch, channels, height, width = obs.shape
    half = block // 2
    rows_half, cols_half = ego_reach_of((height, width), block, reach)
    # integral[r, c] = sum of obs[:r, :c]; a block's sum is four corners of it (indices clamped to the map)
    integral = F.pad(obs.cumsum(2).cumsum(3), (1, 0, 1, 0)).reshape(batch, channels, -1)
    own = obs[:, CH_OWN].reshape(batch, -1).argmax(dim=1)
    own_r, own_c = own // width, own % width
    centres_r = own_r[:, None] + torch.arange(-rows_half, rows_half + 1, device=obs.device) * block
    centres_c = own_c[:, None] + torch.arange(-cols_half, cols_half + 1, device=obs.device) * block
    top, bottom = (centres_r - half).clamp(0, height), (centres_r + half + 1).clamp(0, height)  # (B, 2R + 1)
    left, right = (centres_c - half).clamp(0, width), (centres_c + half + 1).clamp(0, width)  # (B, 2Q + 1)

    def corner(r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        index = (r[:, :, None] * (width + 1) + c[:, None, :]).reshape(batch, 1, -1)
        return torch.gather(integral, 2, index.expand(batch, channels, -1))

    sums = corner(bottom, right) - corner(top, right) - corner(bottom, left) + corner(top, left)
    return (sums / (block * block)).reshape(batch, channels, 2 * rows_half + 1, 2 * cols_half + 1)


class QNetwork(nn.Module):
    """``forward(obs (B, 4, H, W) float32) -> Q (B, n_actions)`` with a dueling head."""

    def __init__(self, config: NetworkConfig, obs_shape: tuple[int, int, int],
                 n_actions: int = N_ACTIONS) -> None:
        super().__init__()
        self.config = config
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.n_actions = n_actions
        channels = self.obs_shape[0]
        act = nn.LeakyReLU(config.negative_slope)
        if config.kind == "paper":
            self.features = nn.Sequential(
                nn.Conv2d(channels, 64, 3), act,
                nn.Conv2d(64, 32, 3), act,
                nn.Conv2d(32, 16, 3), act,
                nn.Flatten(),
            )
            n_trunk = 3
        elif config.kind == "compact":
            self.features = nn.Sequential(
                nn.Conv2d(channels, 16, 3, stride=2, padding=1), act,
                nn.Conv2d(16, 32, 3, stride=2, padding=1), act,
                nn.Conv2d(32, 16, 3, padding=1), act,
                nn.Flatten(),
            )
            n_trunk = 1
        elif config.kind == "ego":
            self.features = None
            n_trunk = 0
        else:
            raise ValueError(f"kind: unknown network {config.kind!r}")
        if self.features is not None:
            with torch.no_grad():
                self.flat_features = int(self.features(torch.zeros(1, *self.obs_shape)).shape[1])
        else:
            probe = torch.zeros(1, *self.obs_shape)
            probe[0, CH_OWN, 0, 0] = 1.0
            self.flat_features = int(ego_coarse_view(probe, config.ego_block, config.ego_reach).numel())

        def dense(n_in: int, n_out: int, *, place: str = "hidden") -> nn.Module:
            """A noisy layer where ``config.noise_in`` puts noise (``place``: "hidden", "stream", "output")."""
            noisy = config.noisy and place in NOISY_PLACES[config.noise_in]
            return NoisyLinear(n_in, n_out, config.sigma0) if noisy else nn.Linear(n_in, n_out)

        hidden = config.hidden
        trunk: list[nn.Module] = []
        for i in range(n_trunk):
            trunk += [dense(self.flat_features if i == 0 else hidden, hidden), act]
        self.trunk = nn.Sequential(*trunk)
        # a distributional head (``quantiles`` N > 0) has N outputs per stream and heading, in that order
        self.n_quantiles = config.quantiles
        per_output = max(1, config.quantiles)
        self.value = nn.Sequential(dense(hidden, hidden, place="stream"), act,
                                   dense(hidden, per_output, place="output"))
        self.advantage = nn.Sequential(dense(hidden, hidden, place="stream"), act,
                                       dense(hidden, n_actions * per_output, place="output"))
        self.window = {"compact": SURROUNDINGS, "ego": config.ego_window}.get(config.kind, 0)
        self.block = config.ego_block
        self.reach = config.ego_reach
        if self.window:
            self.surroundings = nn.Sequential(dense(channels * self.window**2, hidden), act)
        if config.kind == "ego":
            self.coarse = nn.Sequential(dense(self.flat_features, hidden), act)
            self.trunk = nn.Sequential(dense(2 * hidden, hidden), act)

    def inputs(self, obs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """What the layers read, from full observations ``(B, 4, H, W)``: for ``ego`` the two views
        ``(boat_window (B, 4 * 9 * 9), coarse view (B, 4 * 25 * 17))``, for ``compact`` ``(obs, boat_window
        (B, 4 * 7 * 7))``, for ``paper`` ``(obs,)``. They hold
        no parameter, so an update computes them once for the online and the target network."""
        if self.features is None:  # ego
            far = ego_coarse_view(obs, self.block, self.reach)
            return boat_window(obs, self.window), far.reshape(obs.shape[0], -1)
        if self.window:  # compact: the map and the boat window
            return obs, boat_window(obs, self.window)
        return (obs,)

    def inputs_from_compact(self, geometry: LakeGeometry, uncertainty: np.ndarray, cells: np.ndarray,
                            agent: np.ndarray, device: torch.device | str = "cpu") -> tuple[torch.Tensor, ...]:
        """``inputs`` of compact observations (a sampled batch: ``common.lake.obs``): for ``ego`` the views
        straight from them (``build_ego_views``, no full maps), for the others ``inputs`` of the full maps."""
        if self.features is None:
            near, far = build_ego_views(geometry, uncertainty, cells, agent, self.window, self.block, self.reach)
            return torch.from_numpy(near).to(device), torch.from_numpy(far).to(device)
        return self.inputs(torch.from_numpy(build_observations(geometry, uncertainty, cells, agent)).to(device))

    def streams(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The dueling streams of ``inputs(obs)``: V ``(B, 1)`` and A ``(B, n_actions)`` (with ``quantiles``
        N > 0: ``(B, N)`` and ``(B, n_actions * N)``, heading-major)."""
        if self.features is None:  # ego
            near, far = inputs
            h = self.trunk(torch.cat([self.surroundings(near), self.coarse(far)], dim=1))
            return self.value(h), self.advantage(h)
        h = self.trunk(self.features(inputs[0]))
        if self.window:  # compact
            h = h + self.surroundings(inputs[1])
        return self.value(h), self.advantage(h)

    def q_values(self, *inputs: torch.Tensor) -> torch.Tensor:
        """Q ``(B, n_actions)`` of ``inputs(obs)``: ``Q = V + A - mean_a A`` (Eq. 19); with a distributional
        head the mean of the heading's quantiles."""
        if self.n_quantiles:
            return self.quantile_values(*inputs).mean(dim=2)
        value, advantage = self.streams(*inputs)
        return value + advantage - advantage.mean(dim=1, keepdim=True)

    def quantile_values(self, *inputs: torch.Tensor) -> torch.Tensor:
        """The distributional head's quantiles ``(B, n_actions, N)`` of ``inputs(obs)``, the dueling rule per
        quantile (``Z_j = V_j + A_j - mean_a A_j``, Rainbow's combination) for the levels
        ``(2 j + 1) / (2 N)``, ``j = 0 .. N - 1`` (``quantile_levels``). Only for ``quantiles`` > 0."""
        if not self.n_quantiles:
            raise ValueError("quantiles: this network has an expected-value head (network.quantiles = 0)")
        value, advantage = self.streams(*inputs)
        value = value.reshape(value.shape[0], 1, self.n_quantiles)
        advantage = advantage.reshape(advantage.shape[0], self.n_actions, self.n_quantiles)
        return value + advantage - advantage.mean(dim=1, keepdim=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs ``(B, 4, H, W)`` float32 -> Q ``(B, n_actions)``."""
        return self.q_values(*self.inputs(obs))

    def noisy_layers(self) -> list[NoisyLinear]:
        return [m for m in self.modules() if isinstance(m, NoisyLinear)]

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        """Draw a new noise sample in every noisy layer (no-op for a plain network)."""
        for layer in self.noisy_layers():
            layer.reset_noise(generator)

    def set_noise(self, enabled: bool) -> None:
        """``False``: the noisy layers use their mean weights (greedy evaluation)."""
        for layer in self.noisy_layers():
            layer.noise_enabled = enabled


def build_network(
    config: NetworkConfig, obs_shape: tuple[int, int, int], n_actions: int = N_ACTIONS, device: str = "cpu"
) -> QNetwork:
    """The Q-network for observations of ``obs_shape`` = (4, H, W), float32 on ``device``."""
    return QNetwork(config, obs_shape, n_actions).to(device)


@contextlib.contextmanager
def noise_off(network: QNetwork) -> Iterator[QNetwork]:
    """Act with mean weights inside the block; the previous noise setting comes back afterwards."""
    before = [layer.noise_enabled for layer in network.noisy_layers()]
    network.set_noise(False)
    try:
        yield network
    finally:
        for layer, enabled in zip(network.noisy_layers(), before, strict=True):
            layer.noise_enabled = enabled


# ----------------------------------------------------------------------------------------------------------
# Exploration without noise: epsilon-greedy.


def epsilon_at(progress: float, config: LearnerConfig) -> float:
    """Epsilon after ``progress`` (fraction of training done, 0..1): linear from ``epsilon_start`` to
    ``epsilon_end`` over the first ``epsilon_fraction`` of training, then constant (Table 2: 1 -> 0.05 over
    the first 33%)."""
    if config.epsilon_fraction <= 0:
        return config.epsilon_end
    t = min(max(progress / config.epsilon_fraction, 0.0), 1.0)
    return config.epsilon_start + t * (config.epsilon_end - config.epsilon_start)


# ----------------------------------------------------------------------------------------------------------
# Size and cost.


def parameter_count(network: nn.Module) -> int:
    """Number of learnable scalars (a noisy layer counts its mu and sigma), frozen or not."""
    return sum(p.numel() for p in network.parameters())


def flops_per_forward(network: nn.Module, obs_shape: tuple[int, int, int]) -> int:
    """Multiply-adds of the convolutions and dense layers for one observation (FLOPs ~= 2x this).

    Counted with forward hooks on a batch of one: a convolution costs
    ``out elements x (in/groups) x kh x kw``, a dense layer ``in x out``. Activations, biases and the noise
    arithmetic are not counted.
    """
    total = 0

    def count(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, nn.Conv2d):
            kh, kw = module.kernel_size
            total += output[0].numel() * (module.in_channels // module.groups) * kh * kw
        elif isinstance(module, nn.Linear | NoisyLinear):
            total += module.in_features * module.out_features

    hooks = [m.register_forward_hook(count) for m in network.modules()
             if isinstance(m, nn.Conv2d | nn.Linear | NoisyLinear)]
    try:
        device = next(network.parameters()).device
        with torch.no_grad():
            network(torch.zeros(1, *obs_shape, device=device))
    finally:
        for hook in hooks:
            hook.remove()
    return total


# ----------------------------------------------------------------------------------------------------------
# Weights as named arrays, for broadcasting to the actors.


def check_state_shapes(expected: dict[str, torch.Tensor], given: dict[str, object],
                       what: str = "weights") -> None:
    """Raise ``ValueError`` naming the first missing key, extra key, or key whose shape differs."""
    missing = [k for k in expected if k not in given]
    if missing:
        raise ValueError(f"{what}: missing parameter {missing[0]!r} ({len(missing)} missing)")
    extra = [k for k in given if k not in expected]
    if extra:
        raise ValueError(f"{what}: unexpected parameter {extra[0]!r} ({len(extra)} unexpected)")
    for key, want in expected.items():
        got = tuple(getattr(given[key], "shape", ()))
        if got != tuple(want.shape):
            raise ValueError(f"{what}: parameter {key!r} has shape {got}, "
                             f"the network expects {tuple(want.shape)}")


def state_to_arrays(network: nn.Module, dtype: type = np.float16) -> dict[str, np.ndarray]:
    """The network's state as ``{name: array}`` in ``dtype`` (contiguous, on the CPU)."""
    return {name: np.ascontiguousarray(t.detach().cpu().numpy().astype(dtype))
            for name, t in network.state_dict().items()}


def load_arrays(network: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Copy named arrays (any float dtype) into the network; strict about keys and shapes."""
    state = network.state_dict()
    check_state_shapes(state, arrays)
    with torch.no_grad():
        for name, tensor in state.items():
            tensor.copy_(torch.from_numpy(np.asarray(arrays[name], dtype=np.float32)))


def widen_coarse_view(weights: dict[str, torch.Tensor], config: NetworkConfig, obs_shape: tuple[int, int, int],
                      reach: int) -> dict[str, torch.Tensor]:
    """The weights of an ``ego`` network trained on one map (``obs_shape``, ``ego_reach`` 0) for the same network
    with a fixed ``reach`` (``NetworkConfig.ego_reach``): the coarse layer's input weights placed at their
    blocks of the wider view, zeros at the new blocks. On the map it was trained on the new blocks are always
    off the map (they read 0), so the widened network computes exactly what the original did there, and acts
    on any other map too: where a map-independent policy starts from the specialist."""
    if config.kind != "ego" or config.ego_reach != 0:
        raise ValueError(f"network: only an ego network fitted to its map widens (kind {config.kind!r}, "
                         f"ego_reach {config.ego_reach})")
    rows_half, cols_half = ego_reach_of(tuple(obs_shape[1:]), config.ego_block)
    if reach < max(rows_half, cols_half):
        raise ValueError(f"reach: {reach} blocks would cut the trained view ({rows_half} x {cols_half} each way)")
    channels = obs_shape[0]
    old = (channels, 2 * rows_half + 1, 2 * cols_half + 1)
    out = {}
    for key, value in weights.items():
        if key.startswith("coarse.0.") and value.ndim == 2 and value.shape[1] == int(np.prod(old)):
            grid = value.reshape(value.shape[0], *old)
            wide = value.new_zeros(value.shape[0], channels, 2 * reach + 1, 2 * reach + 1)
            wide[:, :, reach - rows_half:reach + rows_half + 1, reach - cols_half:reach + cols_half + 1] = grid
            out[key] = wide.reshape(value.shape[0], -1)
        else:
            out[key] = value
    return out
