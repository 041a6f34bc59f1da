"""Shared building blocks of every world model.

All recurrent blocks are *functional*: they take the recurrent state as an argument and return
the new state, so the state lives exactly as long as the sequence that owns it (created by
``init_state`` at the start of a sequence, threaded through every step, dropped afterwards).
This rules out the published-code defect of a module that resets its hidden state on every
forward call, and the opposite one of state leaking from one sequence into the next.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LSTMState = list[tuple[Tensor, Tensor]]


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers of widths ``dims`` with SiLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(dims):
        layers += [nn.Linear(a, b), nn.SiLU()]
    return nn.Sequential(*layers[:-1])


def norm2d(kind: str, ch: int) -> nn.Module:
    return nn.BatchNorm2d(ch) if kind == "batch" else nn.Identity()


def norm1d(kind: str, ch: int) -> nn.Module:
    return nn.BatchNorm1d(ch) if kind == "batch" else nn.Identity()


class Encoder(nn.Module):
    """DCGAN-64 encoder: 4 stride-2 conv4x4 + norm + LeakyReLU(0.2), then conv4x4 -> g_dim.

    ``x: (B, C, 64, 64)`` -> ``h: (B, g_dim)`` in (-1, 1) and the four intermediate maps
    (B, nf*2^k, 32/2^k, 32/2^k) used as decoder skips; with ``keep_input`` the input frame
    itself is a fifth skip (the base of a residual or masked :class:`Decoder`).
    """

    def __init__(
        self, in_ch: int, g_dim: int, nf: int, norm: str, keep_input: bool = False
    ) -> None:
        super().__init__()
        self.keep_input = keep_input
        chans = [in_ch, nf, nf * 2, nf * 4, nf * 8]
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(chans[k], chans[k + 1], 4, 2, 1),
                norm2d(norm, chans[k + 1]),
                nn.LeakyReLU(0.2),
            )
            for k in range(4)
        )
        self.out = nn.Sequential(nn.Conv2d(nf * 8, g_dim, 4, 1, 0), norm2d(norm, g_dim), nn.Tanh())

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        if x.shape[-2:] != (64, 64):
            raise ValueError(f"encoder expects 64x64 frames, got {tuple(x.shape)}")
        skips = []
        frame = x
        for block in self.blocks:
            x = block(x)
            skips.append(x)
        if self.keep_input:
            skips.append(frame)
        return self.out(x).flatten(1), skips


SCENE_OUTPUTS = ("absolute", "residual", "masked")
# Initial logit of the masked decoder's copy mask: sigmoid(5) = 0.993 of each pixel is copied
# from the base frame before training, and the mask's weights start at zero.
MASK_INIT_LOGIT = 5.0


class Decoder(nn.Module):
    """Mirror of :class:`Encoder` with transposed convs; skips concatenated U-Net style.

    ``h: (B, g_dim)``, skips from the encoder of the current input frame ->
    ``(B, C, 64, 64)`` in [0, 1]. ``output`` (``ModelConfig.scene_output``):

    - ``"absolute"``: the frame itself (Sigmoid; the paper's);
    - ``"residual"``: the change from the base frame, the fifth skip
      (``Encoder(keep_input=True)``), Tanh; the frame is ``clamp(base + change, 0, 1)``;
    - ``"masked"``: a colour image (Sigmoid) and a one-channel copy mask ``m`` (Sigmoid); the
      frame is ``m * base + (1 - m) * colour``. Where the scene stands still the mask
      saturates towards 1 and the copy is exact; an additive change cannot settle at exactly
      zero under L1 and leaves a diffuse noise floor on every still pixel.
    """

    def __init__(
        self, out_ch: int, g_dim: int, nf: int, norm: str, output: str = "absolute"
    ) -> None:
        super().__init__()
        if output not in SCENE_OUTPUTS:
            raise ValueError(f"output={output!r}; allowed: {SCENE_OUTPUTS}")
        self.output, self.out_ch = output, out_ch
        self.inp = nn.Sequential(
            nn.ConvTranspose2d(g_dim, nf * 8, 4, 1, 0), norm2d(norm, nf * 8), nn.LeakyReLU(0.2)
        )
        chans = [nf * 8, nf * 4, nf * 2, nf]
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.ConvTranspose2d(chans[k] * 2, chans[k + 1], 4, 2, 1),
                norm2d(norm, chans[k + 1]),
                nn.LeakyReLU(0.2),
            )
            for k in range(3)
        )
        act = {"absolute": nn.Sigmoid(), "residual": nn.Tanh(), "masked": nn.Identity()}[output]
        n_out = out_ch + 1 if output == "masked" else out_ch
        self.out = nn.Sequential(nn.ConvTranspose2d(nf * 2, n_out, 4, 2, 1), act)

    def init_output(self) -> None:
        """Start at the copy of the base frame (after the model's normal initialisation)."""
        conv = self.out[0]
        with torch.no_grad():
            if self.output == "residual":
                conv.weight.zero_()
            elif self.output == "masked":
                conv.weight[:, self.out_ch :].zero_()
                conv.bias[self.out_ch :].fill_(MASK_INIT_LOGIT)

    def forward(self, h: Tensor, skips: list[Tensor]) -> Tensor:
        x = self.inp(h[:, :, None, None])
        for block, skip in zip(self.blocks, (skips[3], skips[2], skips[1]), strict=True):
            x = block(torch.cat([x, skip], 1))
        y = self.out(torch.cat([x, skips[0]], 1))
        if self.output == "absolute":
            return y
        if len(skips) < 5:
            raise ValueError(
                f"a {self.output} decoder needs the base frame as a fifth skip "
                f"(Encoder(keep_input=True)); got {len(skips)} skips"
            )
        base = skips[4]
        if self.output == "residual":
            return (base + y).clamp(0.0, 1.0)
        mask = torch.sigmoid(y[:, self.out_ch :])
        return mask * base + (1 - mask) * torch.sigmoid(y[:, : self.out_ch])


class LSTMStack(nn.Module):
    """SVG's frame predictor: Linear embed -> n stacked LSTMCells -> Linear + Tanh.

    ``step(x (B, in_dim), state) -> (y (B, out_dim), state)``.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.embed = nn.Linear(in_dim, hidden)
        self.cells = nn.ModuleList(nn.LSTMCell(hidden, hidden) for _ in range(layers))
        self.head = nn.Sequential(nn.Linear(hidden, out_dim), nn.Tanh())

    def init_state(self, batch: int, ref: Tensor) -> LSTMState:
        z = ref.new_zeros(batch, self.hidden)
        return [(z, z) for _ in self.cells]

    def _run(self, x: Tensor, state: LSTMState) -> tuple[Tensor, LSTMState]:
        h = self.embed(x)
        new = []
        for cell, s in zip(self.cells, state, strict=True):
            hx, cx = cell(h, s)
            new.append((hx, cx))
            h = hx
        return h, new

    def step(self, x: Tensor, state: LSTMState) -> tuple[Tensor, LSTMState]:
        h, new = self._run(x, state)
        return self.head(h), new


class GaussianLSTM(LSTMStack):
    """SVG's prior / posterior: LSTM stack with mu / logvar heads.

    ``step(x, state, eps)`` -> ``(z, mu, logvar, state)``, ``z = mu + eps * exp(logvar / 2)``
    (reparameterisation; ``eps`` drawn by the caller so sampling is seedable).
    """

    def __init__(self, in_dim: int, z_dim: int, hidden: int, layers: int) -> None:
        super().__init__(in_dim, z_dim, hidden, layers)
        del self.head
        self.mu = nn.Linear(hidden, z_dim)
        self.logvar = nn.Linear(hidden, z_dim)

    def step_gauss(
        self, x: Tensor, state: LSTMState, eps: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, LSTMState]:
        h, new = self._run(x, state)
        mu, logvar = self.mu(h), self.logvar(h)
        return mu + eps * torch.exp(0.5 * logvar), mu, logvar, new


def kl_gaussian(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(mu_q, var_q) || N(mu_p, var_p)) summed over the last dim, shape (...)."""
    kl = (
        0.5 * (logvar_p - logvar_q)
        + (logvar_q.exp() + (mu_q - mu_p) ** 2) / (2 * logvar_p.exp())
        - 0.5
    )
    return kl.sum(-1)


class MMFM(nn.Module):
    """Multi-modal fusion model: two of Linear(d, d) -> BatchNorm1d -> Tanh, d = g + 48."""

    def __init__(self, dim: int, norm: str) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(dim, dim),
            norm1d(norm, dim),
            nn.Tanh(),
            nn.Linear(dim, dim),
            norm1d(norm, dim),
            nn.Tanh(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class TactileEncoder(nn.Module):
    """SVG-TE's MLP over the flattened context taxels: c*48 -> 200 -> 200 -> 100, Tanh."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.Tanh(),
            nn.Linear(hidden, hidden),
            nn.Tanh(),
            nn.Linear(hidden, out_dim),
            nn.Tanh(),
        )

    def forward(self, taxels: Tensor) -> Tensor:
        """``taxels: (B, c, 48)`` -> ``(B, out_dim)``."""
        return self.net(taxels.flatten(1))


class ACTPCell(nn.Module):
    """ACTP tactile predictor, one step.

    lstm1(x) -> lstm2(cat[out1, state_action]) -> fc1(cat[out2, tactile_t]) + Tanh ->
    fc2 + Tanh -> next taxels (B, 48). Standalone ACTP: x = tactile_t, hidden 200; inside
    SPOTS: x = MMFM_tactile output (g + 48), hidden 400.
    """

    def __init__(self, in_dim: int, sa_dim: int, tactile_dim: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.lstm1 = nn.LSTMCell(in_dim, hidden)
        self.lstm2 = nn.LSTMCell(hidden + sa_dim, hidden)
        self.fc1 = nn.Linear(hidden + tactile_dim, hidden)
        self.fc2 = nn.Linear(hidden, tactile_dim)

    def init_state(self, batch: int, ref: Tensor) -> LSTMState:
        z = ref.new_zeros(batch, self.hidden)
        return [(z, z), (z, z)]

    def step(
        self, x: Tensor, state_action: Tensor, tactile: Tensor, state: LSTMState
    ) -> tuple[Tensor, LSTMState]:
        h1, c1 = self.lstm1(x, state[0])
        h2, c2 = self.lstm2(torch.cat([h1, state_action], 1), state[1])
        out = torch.tanh(self.fc1(torch.cat([h2, tactile], 1)))
        return torch.tanh(self.fc2(out)), [(h1, c1), (h2, c2)]

    def step_jvp(
        self,
        x: Tensor,
        state_action: Tensor,
        tactile: Tensor,
        state: LSTMState,
        tangents: Tensor,
    ) -> tuple[Tensor, LSTMState, Tensor]:
        """:meth:`step` plus its forward-mode derivative along state-action directions.

        tangents (T, sa_dim): directions of ``state_action`` shared by all rows (x, tactile
        and the state held fixed). Returns (next taxels (B, 48), state, d taxels (T, B, 48)).
        Written out by hand (one LSTM cell, two layers) so it costs two small matmuls per
        tangent instead of a dual-number pass through the whole step.
        """
        H = self.hidden
        l2 = self.lstm2
        h1, c1 = self.lstm1(x, state[0])
        h_prev, c_prev = state[1]
        gates = F.linear(torch.cat([h1, state_action], 1), l2.weight_ih, l2.bias_ih)
        gates = gates + F.linear(h_prev, l2.weight_hh, l2.bias_hh)
        gi, gf, gg, go = gates.chunk(4, 1)
        i, f, g, o = gi.sigmoid(), gf.sigmoid(), gg.tanh(), go.sigmoid()
        c2 = f * c_prev + i * g
        t2 = c2.tanh()
        h2 = o * t2
        out = torch.tanh(self.fc1(torch.cat([h2, tactile], 1)))
        y = torch.tanh(self.fc2(out))
        # the tangent of the gate pre-activations: sa enters lstm2 linearly
        dgates = tangents @ l2.weight_ih[:, H:].T  # (T, 4H)
        di, df, dg, do = (d[:, None] for d in dgates.chunk(4, 1))  # (T, 1, H)
        dc2 = f * (1 - f) * df * c_prev + i * (1 - i) * di * g + i * (1 - g * g) * dg
        dh2 = o * (1 - o) * do * t2 + o * (1 - t2 * t2) * dc2  # (T, B, H)
        dout = (1 - out * out) * (dh2 @ self.fc1.weight[:, :H].T)
        dy = (1 - y * y) * (dout @ self.fc2.weight.T)
        return y, [(h1, c1), (h2, c2)], dy


class PoseReadout(nn.Module):
    """Object-pose head on a scene embedding: (B, g) -> (B, 4) = x, y, cos yaw, sin yaw."""

    def __init__(self, g_dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(g_dim, hidden), nn.ReLU(), nn.Linear(hidden, 4))

    def forward(self, h: Tensor) -> Tensor:
        return self.net(h)


class DeltaReadout(nn.Module):
    """A small MLP readout of recurrent states, (B, d) -> (B, out_dim). The delta readout's
    (out_dim 3): the object-centric pose increment dx / s, dy / s, dyaw of the target object
    over one step (s = the model's ``pose_scale``); the patch head's (out_dim 2): the hidden
    friction patch's grid cell."""

    def __init__(self, in_dim: int, hidden: int = 64, out_dim: int = 3) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))

    def forward(self, h: Tensor) -> Tensor:
        return self.net(h)


def taxels_to_image(taxels: Tensor) -> Tensor:
    """SVTG's tactile image: ``(B, 48)`` normalised taxels in [-1, 1] (layout
    ``(row*4+col)*3+axis``) -> ``(B, 3, 64, 64)`` in [0, 1] by bicubic upscaling (channels
    normal, shear x, shear y). Mapped to [0, 1] as ``(t + 1) / 2`` so the Sigmoid decoder
    can reproduce it."""
    grid = (taxels.reshape(-1, 4, 4, 3).permute(0, 3, 1, 2) + 1.0) * 0.5
    return F.interpolate(grid, size=(64, 64), mode="bicubic", align_corners=False)


def _bicubic_pinv(device: torch.device, dtype: torch.dtype) -> Tensor:
    # Bicubic upscaling is separable and linear: img = U grid U^T with U (64, 4). Its
    # pseudo-inverse P (4, 64) reads a grid back exactly from any image in U's range and in
    # the least-squares sense from a predicted one.
    basis = torch.eye(4, dtype=torch.float64).reshape(4, 1, 4, 1)
    u = F.interpolate(basis, size=(64, 1), mode="bicubic", align_corners=False)[:, 0, :, 0].T
    return torch.linalg.pinv(u).to(device=device, dtype=dtype)


def image_to_taxels(img: Tensor) -> Tensor:
    """Readout inverse of :func:`taxels_to_image` (exact on its outputs), mapped back to
    [-1, 1]: ``(B, 3, 64, 64)`` -> ``(B, 48)``."""
    p = _bicubic_pinv(img.device, img.dtype)
    grid = torch.einsum("ih,bchw,jw->bcij", p, img, p) * 2.0 - 1.0
    return grid.permute(0, 2, 3, 1).reshape(img.shape[0], 48)
