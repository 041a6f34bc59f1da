"""The belief-state API: filter real observations one control step at a time
(:meth:`BeliefAPI.observe`) and imagine K candidate futures from the belief without
re-encoding the context (:meth:`BeliefAPI.imagine`); the controller plans with it, the
control objective trains through it and :meth:`BeliefAPI.rollout_belief` evaluates with it.

A belief state is a plain dict, carried by the caller over a whole episode:

- ``t``: int, observations filtered so far (0: nothing seen yet); ``batch``: int, rows B
  (one per independent episode);
- ``pose0 (B, pose_dim)``: the first observed pose, the reference of every action input
  ``sa = cat(pose0, pose_i)`` (as the window's first pose in training); ``pose (B,
  pose_dim)``: the last observed pose;
- ``h (B, g_dim)``: embedding of the last observed frame (scene models); ``skips``: its 4
  encoder maps (decoder skips) and, with scene_output "residual" / "masked", the frame itself
  as a fifth (the decoder's base);
- ``tactile (B, 48)``: the last observed normalised taxels (models that read taxels);
  ``tac_hist (B, c, 48)``: the last c taxels, oldest first (SVG-TE's encoder input);
- ``pred``, ``prior``, ``post``: LSTM states ``[(h, c)] * layers`` of the frame predictor,
  the learned prior and the posterior (scene / stochastic models); ``actp``: the tactile
  pipeline's two LSTM states (SPOTS family, ACTP).

All tensors are float32 on the model's device; nothing in a state is modified in place.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from .heads import pose_xy_yaw
from .step import StepCore, eval_mode, stack_steps, tile

_RECURRENT = ("pred", "prior", "post", "actp")


class BeliefAPI(StepCore):
    """Filtering and imagination on explicit belief states (see the module docstring)."""

    def initial_state(self, batch: int = 1) -> dict[str, Any]:
        """An empty belief for ``batch`` episodes (``t == 0``); see the state contents above."""
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch={batch!r}; must be an int >= 1")
        return {"t": 0, "batch": batch}

    def _check_state(self, state: Any, need_obs: bool) -> None:
        if not isinstance(state, dict) or "t" not in state or "batch" not in state:
            raise ValueError("state must be a belief dict from initial_state() / observe()")
        if need_obs and state["t"] < 1:
            raise ValueError("the belief has no observation yet: call observe(state, obs) first")

    def _first_belief(
        self, enc: tuple[Tensor, list[Tensor]] | None, tactile: Tensor | None, pose: Tensor
    ) -> dict[str, Any]:
        """The belief after the first observation: fresh recurrent states, nothing predicted."""
        c = self.config
        B = pose.shape[0]
        new: dict[str, Any] = {"t": 1, "batch": B, "pose0": pose, "pose": pose}
        if c.scene:
            new["h"], new["skips"] = enc
            new["pred"] = self.predictor.init_state(B, pose)
            if c.stochastic:
                new["prior"] = self.prior.init_state(B, pose)
                new["post"] = self.posterior.init_state(B, pose)
        if self.needs_tactile:
            new["tactile"] = tactile
            new["tac_hist"] = tactile[:, None].expand(B, c.context, -1)
        if c.tactile_pipeline:
            new["actp"] = self.actp.init_state(B, pose)
        return new

    def _observe_step(
        self,
        state: dict[str, Any],
        enc: tuple[Tensor, list[Tensor]] | None,
        tactile: Tensor | None,
        pose: Tensor,
        latent: str,
        generator: torch.Generator | None,
        decode: bool,
    ) -> tuple[dict[str, Any], dict[str, Tensor]]:
        """One filtering step on an encoded frame (h, skips) | None, taxels (B, 48) | None
        and pose (B, 7). Returns the new state and the step's one-step predictions of this
        frame (empty at t == 0)."""
        c = self.config
        if state["t"] == 0:
            return self._first_belief(enc, tactile, pose), {}
        B = pose.shape[0]
        sa = self._action(state["pose0"], state["pose"], pose)
        tac_hist = te_code = None
        if self.needs_tactile:
            tac_hist = torch.cat([state["tac_hist"][:, 1:], tactile[:, None]], 1)
            if c.tactile_encoder:
                te_code = self.tactile_encoder(tac_hist)
        eps = post_in = None
        if self.draws_latents:
            eps = self._randn(B, generator, pose.device, pose.dtype)
            if latent == "posterior":
                post_in = self._latent_input(enc[0], tactile)
        rec = {k: state[k] for k in _RECURRENT if k in state}
        o, rec = self._core_step(
            rec, state.get("h"), state.get("tactile"), te_code, sa, eps, post_in, decode,
            state.get("skips"),
        )  # fmt: skip
        if c.patch_weight > 0:  # filter steps only: imagine (the planner's hot path) skips it
            o["patch"] = self.patch_head(self._belief_features(rec))
        new = {**state, **rec, "t": state["t"] + 1, "pose": pose}
        if c.scene and enc is not None:  # None: an unseen frame (observe's caller sets h)
            new["h"], new["skips"] = enc
        if self.needs_tactile:
            new["tactile"], new["tac_hist"] = tactile, tac_hist
        return new, o

    def _filter(
        self,
        enc: tuple[Tensor, list[Tensor]] | None,
        tactile: Tensor | None,
        pose: Tensor,
        frames: int,
        latent: str,
        generator: torch.Generator | None,
        decode: bool,
    ) -> tuple[dict[str, Any], list[dict[str, Tensor]]]:
        """Filter frames ``0 .. frames-1`` of a batch from an empty belief.

        enc: the frames' encodings ``(h (B, n, g), skips [(B, n, ...)])`` (scene models, n >=
        frames) or None; tactile (B, n, 48) | None; pose (B, n, 7). ``latent`` as in
        :meth:`observe` (a deterministic model always "prior"). Returns the belief and the
        one-step predictions of frames ``1 .. frames-1``."""
        latent = latent if self.config.stochastic else "prior"
        tac = tactile if self.needs_tactile else None
        state = self.initial_state(pose.shape[0])
        steps: list[dict[str, Tensor]] = []
        for t in range(frames):
            enc_t = (enc[0][:, t], [s[:, t] for s in enc[1]]) if enc is not None else None
            state, o = self._observe_step(
                state, enc_t, tac[:, t] if tac is not None else None, pose[:, t], latent,
                generator, decode,
            )  # fmt: skip
            if t > 0:
                steps.append(o)
        return state, steps

    def observe(
        self,
        state: dict[str, Any],
        obs: dict[str, Tensor | None],
        latent: str = "posterior",
        generator: torch.Generator | None = None,
        frame: str = "observed",
    ) -> dict[str, Any]:
        """One filtering step per real control step; returns the new belief.

        obs: ``image (B, 3, 64, 64)`` float [0, 1] (scene models), ``tactile (B, 48)``
        normalised (models that read taxels), ``pose (B, 7)`` normalised; the batch dim may
        be left out for B = 1. ``latent``: "posterior" (z inferred from the observed frame,
        the teacher-forced filter of training) or "prior" (z sampled from the prior; with
        the same ``generator`` this reproduces :meth:`predict`'s context steps). ``frame``:
        "observed" (the image is the camera's) or "predicted" (the camera did not see the
        scene, e.g. occluded: no image is read, the scene input is the model's own prediction
        of this frame, its latent ``g`` with the prior's z, as :meth:`imagine`'s step 1 from
        this belief with this pose; the decoder skips stay the last observed frame's; the taxels
        and pose are the observed ones, so a tactile pipeline keeps filtering live touch).
        Runs in eval mode without gradients (the mode is restored).
        """
        c = self.config
        self._check_state(state, need_obs=frame == "predicted")
        if latent not in ("posterior", "prior"):
            raise ValueError(f"latent={latent!r}; allowed: 'posterior', 'prior'")
        if frame not in ("observed", "predicted"):
            raise ValueError(f"frame={frame!r}; allowed: 'observed', 'predicted'")
        dev = next(self.parameters()).device
        B = state["batch"]

        def get(key: str, shape: tuple[int, ...], needed: bool) -> Tensor | None:
            v = obs.get(key)
            if v is None:
                if needed:
                    raise ValueError(f"model {c.name!r} needs obs[{key!r}] (B, {shape})")
                return None
            v = torch.as_tensor(v, dtype=torch.float32, device=dev)
            if tuple(v.shape) == shape:
                v = v.unsqueeze(0)
            if tuple(v.shape) != (B, *shape):
                raise ValueError(f"obs[{key!r}] must be {(B, *shape)}; got {tuple(v.shape)}")
            return v

        pose = get("pose", (c.pose_dim,), True)
        tactile = get("tactile", (c.tactile_dim,), self.needs_tactile)
        tac = tactile if self.needs_tactile else None
        if frame == "predicted":
            with eval_mode(self), torch.no_grad():
                # the frame the model predicts from the last belief is taken as this one's
                # encoding (the latent fast path's feedback, as in imagine); z from the prior
                new, o = self._observe_step(
                    state, None, tac, pose, "prior", generator, decode=False
                )  # fmt: skip
            if c.scene:
                new["h"], new["skips"] = o["g"], state["skips"]
            return new
        image = get("image", (3, 64, 64), c.scene)
        with eval_mode(self), torch.no_grad():
            enc = self._encode(image, tactile) if c.scene else None
            new, _ = self._observe_step(
                state, enc, tac, pose, latent, generator, decode=False
            )  # fmt: skip
        return new

    def _pose_tangents(self, sa: Tensor) -> Tensor:
        """d sa / d (x, y) of the planned pose ``(2, sa_dim)``: sa = cat(pose0, pose_i
        [, step_input * step]) (the forward-mode directions of ``taxel_jacobian``)."""
        c = self.config
        if not c.tactile_pipeline:
            raise ValueError(f"taxel_jacobian needs a tactile pipeline; model {c.name!r} has none")
        tangents = torch.zeros(2, sa.shape[1], dtype=sa.dtype, device=sa.device)
        tangents[0, c.pose_dim], tangents[1, c.pose_dim + 1] = 1.0, 1.0
        if c.step_input:
            k = 2 * c.pose_dim
            tangents[0, k], tangents[1, k + 1] = c.step_input, c.step_input
        return tangents

    def _imagine(
        self,
        state: dict[str, Any],
        fut: Tensor,
        noise_rows: int,
        generator: torch.Generator | None,
        decode: bool,
        jac_rows: bool = False,
    ) -> dict[str, list[Tensor]]:
        """Prior rollout of N = fut.shape[0] rows from a belief of B rows (row r continues
        belief row r % B) with ``noise_rows`` latent draws per step shared as row r ->
        draw r % noise_rows. fut (N, H, 7). Returns per-step lists g, full, tactile, dpose
        and, with ``jac_rows``, ``tactile_jac`` (N, 48, 2): d taxels of step 1 / d the
        first planned pose's x, y (forward mode through the tactile pipeline, in the same
        step; the taxels of step 1 depend on the candidate only through that pose)."""
        c = self.config
        B, N, H = state["batch"], fut.shape[0], fut.shape[1]
        if N % B or N % noise_rows:
            raise ValueError(f"{N} rollout rows are not a multiple of {B} and {noise_rows}")
        reps = N // B
        rec = tile({k: state[k] for k in _RECURRENT if k in state}, reps)
        pose0 = tile(state["pose0"], reps)
        last_pose = tile(state["pose"], reps)
        te_code = None
        if c.tactile_encoder:
            te_code = tile(self.tactile_encoder(state["tac_hist"]), reps)
        last_h = tile(state.get("h"), reps)
        last_sk = tile(state.get("skips"), reps) if decode or c.skips == "last_observed" else None
        tac_in = tile(state.get("tactile"), reps)
        h_in, skips = last_h, last_sk
        out: dict[str, list[Tensor]] = {"g": [], "full": [], "tactile": [], "dpose": []}
        prev: dict[str, Tensor] = {}
        for j in range(H):
            if j > 0:
                tac_in = prev["tactile"]
                if c.scene:
                    h_in, skips = self._feedback(prev["g"], prev.get("full"), decode)
            sa = self._action(pose0, last_pose if j == 0 else fut[:, j - 1], fut[:, j])
            eps = None
            if self.draws_latents:
                draw = self._randn(noise_rows, generator, fut.device, fut.dtype)
                eps = draw.repeat(N // noise_rows, 1)
            dec_sk = skips if c.skips == "current" else last_sk
            tangents = self._pose_tangents(sa) if j == 0 and jac_rows else None
            prev, rec = self._core_step(
                rec, h_in, tac_in, te_code, sa, eps, None, decode, dec_sk, tangents
            )
            if tangents is not None:
                out["tactile_jac"] = prev["tactile_tangent"].permute(1, 2, 0)  # (N, 48, 2)
            for k in ("g", "full", "tactile", "dpose"):
                if prev.get(k) is not None:
                    out[k].append(prev[k])
        return out

    def imagine(
        self,
        state: dict[str, Any],
        future_poses: Tensor,
        n_samples: int = 1,
        decode: bool = False,
        generator: torch.Generator | None = None,
        taxel_jacobian: bool = False,
    ) -> dict[str, Tensor | None]:
        """Roll the prior out for K candidates from one belief (B = 1), no context re-encoded.

        future_poses (K, H, 7) normalised planned poses. Common random numbers: each step
        draws ``n_samples`` latent noises, shared by all K candidates (identical candidates
        get identical predictions). Row ``k * n + s`` is candidate k under draw s.
        ``decode``: pixel mode (decode every frame and re-encode it) or the latent fast path.
        ``taxel_jacobian``: also ``tactile_jacobian (K*n, 48, 2)``, d step-1 taxels /
        d (x, y) of the first planned pose (normalised units; tactile-pipeline models).

        Returns ``g (K*n, H, g_dim) | None``, ``image (K*n, H, 3, 64, 64) | None`` (decode),
        ``tactile (K*n, H, 48) | None``, ``object_pose (K*n, H, 3) | None`` (absolute
        readout x, y, yaw; trained readouts only), ``pose_change (K*n, H, 3) | None`` (x, y,
        yaw change of the target object relative to its last observed pose, m / rad; trained
        delta readouts only), all float32. Eval mode, no gradients.
        """
        c = self.config
        self._check_state(state, need_obs=True)
        if state["batch"] != 1:
            raise ValueError(f"imagine plans from one belief (batch 1); got {state['batch']}")
        if not isinstance(n_samples, int) or n_samples < 1:
            raise ValueError(f"n_samples={n_samples!r}; must be an int >= 1")
        dev = next(self.parameters()).device
        fut = torch.as_tensor(future_poses, dtype=torch.float32, device=dev)
        if fut.dim() != 3 or fut.shape[2] != c.pose_dim or fut.shape[1] < 1:
            raise ValueError(f"future_poses must be (K, H, {c.pose_dim}); got {tuple(fut.shape)}")
        with eval_mode(self), torch.no_grad():
            o = self._imagine(
                state, fut.repeat_interleave(n_samples, 0), n_samples, generator, decode,
                jac_rows=taxel_jacobian,
            )  # fmt: skip
        full = stack_steps(o["full"], as_float=True)
        res: dict[str, Tensor | None] = {
            "g": stack_steps(o["g"], as_float=True),
            "image": full[:, :, :3] if full is not None else None,
            "tactile": stack_steps(o["tactile"], as_float=True),
            "object_pose": None,
            "pose_change": None,
        }
        if res["g"] is not None and self.predicts_object_pose:
            with torch.no_grad():
                res["object_pose"] = pose_xy_yaw(self._pose_units(self.pose_head(res["g"])))
        if o["dpose"] and self.predicts_pose_change:
            res["pose_change"] = self._delta_units(stack_steps(o["dpose"], as_float=True)).cumsum(1)
        if taxel_jacobian:
            res["tactile_jacobian"] = o["tactile_jac"].float()
        return res

    def decode_latents(self, state: dict[str, Any], g: Tensor) -> Tensor:
        """Pixels of latent-mode predictions (the best few candidates): g (N, H, g_dim) ->
        (N, H, 3, 64, 64) float [0, 1], decoded with the skips of the last observed frame."""
        self._check_state(state, need_obs=True)
        if not self.config.scene:
            raise ValueError(f"model {self.config.name!r} has no scene decoder")
        if g.dim() != 3 or g.shape[-1] != self.config.g_dim:
            raise ValueError(f"g must be (N, H, {self.config.g_dim}); got {tuple(g.shape)}")
        N, H = g.shape[:2]
        with eval_mode(self), torch.no_grad():
            sk = tile(state["skips"], N * H // state["batch"])
            img = self.decoder(g.flatten(0, 1), sk)[:, :3]
        return img.unflatten(0, (N, H)).float()

    @torch.no_grad()
    def rollout_belief(
        self,
        batch: dict[str, Tensor],
        observed: int | None = None,
        decode: bool = False,
        generator: torch.Generator | None = None,
        latent: str = "posterior",
    ) -> dict[str, Tensor | None]:
        """Evaluation through the belief API on a batch of windows: filter the first
        ``observed`` frames (default: the context) of each row, then imagine the rest with
        the prior (one noise draw per row and step).

        batch: ``image (B, T, 3, 64, 64)``, ``tactile (B, T, 48)``, ``pose (B, T, 7)``.
        Returns ``tactile (B, T-o, 48) | None``, ``image (B, T-o, 3, 64, 64) | None``
        (decode), ``g``, ``object_pose (B, T-o, 4) | None`` (absolute readout, x, y, cos,
        sin) and ``pose_change (B, T-o, 3) | None`` (relative to frame o-1; trained delta
        readouts only). Eval mode (restored afterwards).
        """
        c = self.config
        image, tactile, pose = self._check_batch(batch)
        B, T = pose.shape[:2]
        o = c.context if observed is None else observed
        if not isinstance(o, int) or not 1 <= o < T:
            raise ValueError(f"observed={observed!r}; must be an int in [1, {T - 1}]")
        with eval_mode(self):
            enc = self._encode_frames(image, tactile, slice(None, o)) if c.scene else None
            state, _ = self._filter(enc, tactile, pose, o, latent, generator, decode=False)
            out = self._imagine(state, pose[:, o:], B, generator, decode)
        full = stack_steps(out["full"], as_float=True)
        g = stack_steps(out["g"], as_float=True)
        res: dict[str, Tensor | None] = {
            "g": g,
            "image": full[:, :, :3] if full is not None else None,
            "tactile": stack_steps(out["tactile"], as_float=True),
            "object_pose": self._pose_units(self.pose_head(g))
            if g is not None and self.predicts_object_pose
            else None,
            "pose_change": None,
        }
        if out["dpose"] and self.predicts_pose_change:
            res["pose_change"] = self._delta_units(stack_steps(out["dpose"], as_float=True)).cumsum(
                1
            )
        return res
