"""RL policies next to the MPC: export/load without pickle, policy controllers, MPC as a policy.

- ``export_policy(model, out_dir, ...)``: the deterministic actor of a stable-baselines3 SAC,
  sb3-contrib TQC or SB3 PPO model (``MultiInputPolicy`` on vector observations) as
  ``policy.safetensors`` (weights) + ``policy.json`` (layout, observation keys, the env
  settings the policy was trained with, provenance, the weights' sha256). SB3's zip (pickle
  inside) is only an optional extra for users.
- ``load_policy(dir) -> RLPolicy``: a torch re-implementation of the SB3 actor MLP (features =
  the observation keys flattened and concatenated in the space's sorted key order, hidden
  Linear + activation layers, the action layer, tanh for SAC/TQC; PPO's mean clipped to the
  action box) that reproduces SB3's ``predict(..., deterministic=True)``. Needs no SB3.
- ``PolicyController``: a loaded policy as a benchmark controller on ``TactilePush-v0``; it
  builds the goal env's observation from the plain env's observation with the builder the
  policy config names (``envs.goal_env:GoalObservation``: resolved at run time, like a gym
  entry point, so the controller package has no import of ``envs``).
  ``anaesthetised=True``: the same policy with its touch taken away (every taxel reads 0 N).
- ``PolicyPrior``: the policy rolled out through the MPC's predictor, the planner's prior
  sequence (``MPCConfig(prior="policy", prior_policy=DIR)``, TD-MPC2-style seeding).
- ``MPCPolicy(controller, env)``: any controller as an SB3-style policy
  (``predict(obs, state, episode_start, deterministic) -> (action, state)``), so SB3's
  ``evaluate_policy`` runs the MPC on ``TactilePushGoal-v0``.
"""

from __future__ import annotations

import importlib
import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from controller.base import Controller
from core.io import atomic_path, sha256_file, write_json

__all__ = [
    "POLICY_FORMAT",
    "ActorMLP",
    "MPCPolicy",
    "PolicyController",
    "PolicyError",
    "PolicyPrior",
    "RLPolicy",
    "export_policy",
    "load_policy",
]

POLICY_FORMAT = "spots-rl-policy/1"
WEIGHTS, CONFIG = "policy.safetensors", "policy.json"
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
ALGOS = ("sac", "tqc", "ppo")
DEFAULT_OBSERVATION = "envs.goal_env:GoalObservation"


class PolicyError(ValueError):
    """A policy directory that cannot be loaded (missing file, bad config, checksum)."""


class ActorMLP(nn.Module):
    """features (B, F) -> action (B, A): Linear + activation per hidden layer, a Linear action
    layer, then tanh (``squash``, SAC/TQC) or a clip to [-1, 1] (PPO's deterministic mean is
    clipped to the action box by SB3 as well); actions are then scaled from [-1, 1] to the box."""

    def __init__(
        self,
        in_dim: int,
        hidden: list[int],
        out_dim: int,
        activation: str,
        squash: bool,
        low: np.ndarray,
        high: np.ndarray,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise PolicyError(f"activation={activation!r}; allowed: {', '.join(ACTIVATIONS)}")
        dims = [in_dim, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(dims))
        self.act = ACTIVATIONS[activation]()
        self.out = nn.Linear(dims[-1], out_dim)
        self.squash = squash
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = self.act(layer(x))
        a = self.out(x)
        if self.squash:
            # SB3 (SAC/TQC): tanh in [-1, 1], then unscale to the box.
            a = torch.tanh(a)
            return self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        return torch.maximum(torch.minimum(a, self.high), self.low)


# ---------------------------------------------------------------------------------- export
def _mlp_layers(seq: nn.Module) -> tuple[list[nn.Linear], str | None]:
    linears, act = [], None
    for m in seq.modules() if not isinstance(seq, nn.Linear) else [seq]:
        if isinstance(m, nn.Linear):
            linears.append(m)
        else:
            for name, cls in ACTIVATIONS.items():
                if type(m) is cls:
                    if act not in (None, name):
                        raise PolicyError(f"mixed activations {act} and {name} in the actor")
                    act = name
    return linears, act


def _actor_layers(model, algo: str) -> tuple[list[nn.Linear], nn.Linear, str, bool]:
    pol = model.policy
    if algo in ("sac", "tqc"):
        actor = pol.actor
        if getattr(actor, "use_sde", False):
            raise PolicyError("gSDE actors are not supported by the export (use_sde=False)")
        hidden, act = _mlp_layers(actor.latent_pi)
        out = actor.mu
        squash = True
    else:
        hidden, act = _mlp_layers(pol.mlp_extractor.policy_net)
        out = pol.action_net
        squash = False
    if not isinstance(out, nn.Linear):
        raise PolicyError(f"the {algo} actor's action layer is {type(out).__name__}, not Linear")
    return hidden, out, act or "relu", squash


def _obs_keys(space) -> list[list]:
    """[[key, shape], ...] in SB3's feature order (the Dict space's key order)."""
    from gymnasium import spaces

    if not isinstance(space, spaces.Dict):
        raise PolicyError(f"policies export from Dict observation spaces, got {space}")
    keys = []
    for k, sub in space.spaces.items():
        if not isinstance(sub, spaces.Box) or len(sub.shape) > 1:
            raise PolicyError(
                f"observation key {k!r} {sub} is not a vector: the export re-implements the "
                "MLP actor only (train with image_obs=False)"
            )
        keys.append([k, list(sub.shape)])
    return keys


def export_policy(
    model,
    out_dir: str | Path,
    algo: str,
    env_kwargs: dict | None = None,
    provenance: dict | None = None,
    observation: str = DEFAULT_OBSERVATION,
    save_zip: bool = False,
) -> Path:
    """Write ``policy.safetensors`` + ``policy.json`` (and ``sb3_model.zip`` if ``save_zip``)
    into ``out_dir``; returns the directory. ``env_kwargs``: the goal env's settings the policy
    was trained with (``achieved_goal``, ``min_pose_confidence``, ``suite``, ...)."""
    from safetensors.torch import save_file

    if algo not in ALGOS:
        raise PolicyError(f"algo={algo!r}; allowed: {', '.join(ALGOS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    hidden, head, act, squash = _actor_layers(model, algo)
    keys = _obs_keys(model.observation_space)
    aspace = model.action_space
    tensors = {}
    for i, lin in enumerate(hidden):
        tensors[f"hidden.{i}.weight"] = lin.weight.detach().cpu().float().contiguous()
        tensors[f"hidden.{i}.bias"] = lin.bias.detach().cpu().float().contiguous()
    tensors["out.weight"] = head.weight.detach().cpu().float().contiguous()
    tensors["out.bias"] = head.bias.detach().cpu().float().contiguous()
    with atomic_path(out / WEIGHTS) as tmp:
        save_file(tensors, str(tmp))
    cfg = {
        "format": POLICY_FORMAT,
        "algo": algo,
        "obs_keys": keys,
        "in_dim": int(sum(math.prod(s) for _, s in keys)),
        "hidden": [int(lin.out_features) for lin in hidden],
        "activation": act,
        "squash": squash,
        "action_low": np.asarray(aspace.low, dtype=np.float64).tolist(),
        "action_high": np.asarray(aspace.high, dtype=np.float64).tolist(),
        "observation": observation,
        "env": dict(env_kwargs or {}),
        "weights_sha256": sha256_file(out / WEIGHTS),
        "provenance": dict(provenance or {}),
    }
    if save_zip:
        with atomic_path(out / "sb3_model.zip") as tmp:
            model.save(str(tmp))
        cfg["sb3_zip"] = "sb3_model.zip"
    write_json(out / CONFIG, cfg)
    return out


# ------------------------------------------------------------------------------------ load
@dataclass
class RLPolicy:
    """A loaded policy: ``config`` (policy.json) and the ``actor`` module."""

    config: dict
    actor: ActorMLP
    path: Path

    @property
    def algo(self) -> str:
        return self.config["algo"]

    @property
    def name(self) -> str:
        return f"rl:{self.algo}"

    def features(self, obs: dict) -> torch.Tensor:
        """Observation dict (each key (B, *shape) or (*shape)) -> (B, F) float32 features."""
        parts = []
        batch = None
        for key, shape in self.config["obs_keys"]:
            if key not in obs:
                raise ValueError(
                    f"observation lacks {key!r} (has {sorted(obs)}); the policy needs "
                    f"{[k for k, _ in self.config['obs_keys']]}"
                )
            x = torch.as_tensor(np.asarray(obs[key]), dtype=torch.float32)
            n = math.prod(shape)
            if tuple(x.shape) == tuple(shape):
                x = x.reshape(1, n)
            elif tuple(x.shape[1:]) == tuple(shape):
                x = x.reshape(x.shape[0], n)
            else:
                raise ValueError(
                    f"observation {key!r} has shape {tuple(x.shape)}; the policy needs "
                    f"{tuple(shape)} or (batch, {', '.join(map(str, shape))})"
                )
            if batch is not None and x.shape[0] != batch:
                raise ValueError(f"observation keys disagree on the batch size ({obs.keys()})")
            batch = x.shape[0]
            parts.append(x)
        return torch.cat(parts, -1)

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        """One observation dict -> (A,) float64 action."""
        return self.actor(self.features(obs))[0].double().numpy()

    @torch.no_grad()
    def predict(self, observation: dict, state=None, episode_start=None, deterministic=True):
        """SB3's ``predict``: batched (B, ...) or single observations -> ((B, A) or (A,)
        actions, state). Exported actors are deterministic."""
        if not deterministic:
            raise ValueError(
                "deterministic=False: an exported policy has only its deterministic actor "
                "(load the optional sb3_model.zip with SB3 to sample)"
            )
        feats = self.features(observation)  # checks the keys and shapes
        single = all(
            tuple(np.shape(observation[k])) == tuple(s) for k, s in self.config["obs_keys"]
        )
        a = self.actor(feats).numpy()
        return (a[0] if single else a), state

    def observer(self, env):
        """The observation builder this policy was trained with, for ``env``'s episode."""
        mod, _, attr = self.config.get("observation", DEFAULT_OBSERVATION).partition(":")
        cls = getattr(importlib.import_module(mod), attr)
        kw = {
            k: self.config["env"][k]
            for k in ("achieved_goal", "image_obs", "min_pose_confidence")
            if k in self.config["env"]
        }
        return cls(env, **kw)


def _policy_dir(path: str | Path) -> Path:
    p = Path(path)
    if not (p / CONFIG).is_file() or not (p / WEIGHTS).is_file():
        raise PolicyError(f"policy {str(p)!r}: not a policy directory (needs {CONFIG} + {WEIGHTS})")
    return p


def load_policy(path: str | Path) -> RLPolicy:
    """Load an exported policy (no pickle: safetensors + JSON), checking the weights' sha256."""
    from safetensors.torch import load_file

    p = _policy_dir(path)
    try:
        cfg = json.loads((p / CONFIG).read_text())
    except json.JSONDecodeError as e:
        raise PolicyError(f"policy {str(p)!r}: {CONFIG} is not valid JSON ({e})") from None
    if cfg.get("format") != POLICY_FORMAT:
        raise PolicyError(
            f"policy {str(p)!r}: format {cfg.get('format')!r}; this code reads {POLICY_FORMAT!r}"
        )
    digest = sha256_file(p / WEIGHTS)
    if digest != cfg.get("weights_sha256"):
        raise PolicyError(
            f"policy {str(p)!r}: {WEIGHTS} sha256 {digest[:12]}... differs from the config's "
            f"{str(cfg.get('weights_sha256'))[:12]}... (corrupt or replaced file)"
        )
    low = np.asarray(cfg["action_low"], dtype=np.float32)
    actor = ActorMLP(
        int(cfg["in_dim"]),
        [int(h) for h in cfg["hidden"]],
        low.size,
        cfg["activation"],
        bool(cfg["squash"]),
        low,
        np.asarray(cfg["action_high"], dtype=np.float32),
    )
    state = load_file(str(p / WEIGHTS))
    state["low"], state["high"] = actor.low.clone(), actor.high.clone()
    try:
        actor.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise PolicyError(f"policy {str(p)!r}: weights do not fit the config ({first})") from None
    actor.eval()
    return RLPolicy(cfg, actor, p)


def policy_files(path: str | Path) -> dict[str, str]:
    """{file: sha256} of a policy directory (identity for caches)."""
    p = _policy_dir(path)
    return {n: sha256_file(p / n) for n in (CONFIG, WEIGHTS)}


# ------------------------------------------------------------------------------ controllers
class PolicyController(Controller):
    """A loaded policy on ``TactilePush-v0`` (the benchmark's env): each step the policy's
    observation is built from the env's observation and info, then the actor acts.

    anaesthetised: the touch ablation (does the policy use its taxels?). The env's taxel
    reading ``obs["tactile"]`` (4, 4, 3), N, is replaced by zeros before the observation
    builder sees it, so the 48 taxel slots of the policy's ``observation`` are 0 and every
    other input (fingertip, joints, the marker pose from the image) is the intact policy's.
    Zero is what a dead sensor reads and what ``TactilePush-v0`` reports out of contact (the
    episode's first reading, as the world-model arms' ``+anaesthetised`` feed). The zeros are
    raw readings: the exported actor takes the raw observation (``policy.json`` holds no
    VecNormalize-like statistics), and a policy that normalised its input would have to
    normalise these zeros like any reading, not be handed a normalised 0 (the mean reading).
    """

    def __init__(
        self, policy: RLPolicy | str | Path, name: str | None = None, anaesthetised: bool = False
    ) -> None:
        self.policy = policy if isinstance(policy, RLPolicy) else load_policy(policy)
        self.anaesthetised = bool(anaesthetised)
        self.name = name or self.policy.name + ("+anaesthetised" if anaesthetised else "")

    def reset(self, env, obs: dict, info: dict) -> None:
        self.observer = self.policy.observer(env)

    def act(self, obs: dict, info: dict) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        if self.anaesthetised:
            obs = {**obs, "tactile": np.zeros_like(obs["tactile"])}
        o = self.observer(obs, info)
        u = self.policy.act(o)
        log = {
            "u_plan": u.tolist(),
            "u": u.tolist(),
            "plan_ms": 1e3 * (time.perf_counter() - t0),
            "intervened": False,
            "filter_status": "off",
            "pose_estimate": np.asarray(o["achieved_goal"], dtype=np.float64).tolist(),
            "pose_confidence": float(self.observer.confidence),
        }
        return u, log


class PolicyPrior:
    """The policy's plan through a predictor: action 0 from the real observation, action h
    from the observation built from the predictor's step h-1 (object pose, taxels, fingertip
    xy; the joint angles and fingertip height/orientation held from the real observation,
    since no predictor predicts them). ``plan`` returns (u0 (2,), sequence (H, 2))."""

    def __init__(self, policy: RLPolicy | str | Path) -> None:
        self.policy = policy if isinstance(policy, RLPolicy) else load_policy(policy)
        if self.policy.config["env"].get("image_obs"):
            raise PolicyError("policy priors need a vector-observation policy (image_obs=False)")

    def reset(self, env, obs: dict, info: dict) -> None:
        self.observer = self.policy.observer(env)

    def plan(self, obs: dict, info: dict, rollout, object_poses, horizon: int):
        """rollout: candidates (1, H, 2) -> predictions; object_poses: predictions -> ((1, H,
        3), (1, H) or None) (the cost's reader)."""
        o = self.observer(obs, info)
        acts = [self.policy.act(o)]
        ee = np.asarray(obs["ee_pose"], dtype=np.float64).copy()
        for h in range(1, horizon):
            seq = np.stack(acts + [acts[-1]] * (horizon - len(acts)))
            pred = rollout(torch.as_tensor(seq[None], dtype=torch.float32))
            pose, conf = object_poses(pred)
            i = h - 1
            ee[:2] = torch.as_tensor(pred["ee_xy"])[0, i].double().numpy()
            tac = pred.get("tactile")
            tac = obs["tactile"] if tac is None else torch.as_tensor(tac)[0, i].numpy()
            c = 1.0 if conf is None else float(torch.as_tensor(conf)[0, i])
            p = torch.as_tensor(pose)[0, i].double().numpy()
            o = self.observer.compose(ee, obs["joint_pos"], tac, p, c, obs["desired_goal"])
            acts.append(self.policy.act(o))
        seq = torch.as_tensor(np.stack(acts), dtype=torch.float32)
        return acts[0], seq


class MPCPolicy:
    """A controller as an SB3-style policy on ``TactilePushGoal-v0``.

    env: the goal env (gymnasium-wrapped or not) or an SB3 ``DummyVecEnv`` of them; the
    controller plans on each sub-env's base env and its full observation (image, taxels, ...),
    which the goal env keeps as ``raw_obs`` / ``raw_info`` (the goal observation alone lacks
    the image). controller: one controller, or a list with one per sub-env. ``predict`` resets
    a sub-env's controller where ``episode_start`` is True (and at the first call), otherwise
    feeds it the new observation (``observe``), then acts.
    """

    def __init__(self, controller: Controller | list[Controller], env) -> None:
        self.goal_envs = self._goal_envs(env)
        ctrls = controller if isinstance(controller, list) else [controller]
        if len(ctrls) != len(self.goal_envs):
            raise ValueError(
                f"{len(ctrls)} controller(s) for {len(self.goal_envs)} env(s): pass one per env"
            )
        self.controllers = ctrls
        self._started = [False] * len(ctrls)

    @staticmethod
    def _goal_envs(env) -> list:
        subs = getattr(env, "envs", None)  # DummyVecEnv
        if subs is None and hasattr(env, "num_envs"):
            raise ValueError(
                f"{type(env).__name__}: MPCPolicy needs the envs in this process (a gymnasium "
                "env or a DummyVecEnv), since the controller reads each env's state"
            )
        out = []
        for e in subs if subs is not None else [env]:
            base = e.unwrapped
            if not hasattr(base, "raw_obs") or not hasattr(base, "inner"):
                raise ValueError(
                    f"{type(base).__name__} is not a TactilePushGoal-v0 env "
                    "(envs.goal_env.TactilePushGoalEnv)"
                )
            out.append(base)
        return out

    def predict(self, observation: dict, state=None, episode_start=None, deterministic=True):
        n = len(self.goal_envs)
        goals = np.asarray(observation["desired_goal"], dtype=np.float64)
        single = goals.shape == (3,)
        goals = goals.reshape(-1, 3)
        if goals.shape[0] != n:
            raise ValueError(f"observation batch {goals.shape[0]} for {n} env(s)")
        starts = (
            np.zeros(n, dtype=bool) if episode_start is None else np.asarray(episode_start, bool)
        )
        actions = np.zeros((n, 2), dtype=np.float32)
        for i, (base, ctrl) in enumerate(zip(self.goal_envs, self.controllers, strict=True)):
            raw, info = base.raw_obs, base.raw_info
            if raw is None or not np.allclose(raw["desired_goal"], goals[i], atol=1e-5):
                raise ValueError(
                    f"env {i}: the observation is not the env's current one (its goal "
                    f"{goals[i].tolist()} differs); predict on the latest observation"
                )
            if starts.reshape(-1)[i] or not self._started[i]:
                ctrl.reset(base.inner, raw, info)
                self._started[i] = True
            else:
                ctrl.observe(raw, info)
            u, _ = ctrl.act(raw, info)
            actions[i] = np.asarray(u, dtype=np.float32)
        return (actions[0] if single else actions), state


def describe(policy: RLPolicy) -> dict[str, Any]:
    """One-line facts of a policy for logs: algo, layers, provenance steps and success."""
    prov = policy.config.get("provenance", {})
    return {
        "algo": policy.algo,
        "hidden": policy.config["hidden"],
        "steps": prov.get("steps"),
        "eval_success": prov.get("eval_success"),
        "smoke": bool(prov.get("smoke", False)),
    }
