"""A Stable-Baselines3 agent as a baseline (key ``sb3``; optional extra ``rl``).

PPO (SB3's defaults, tanh MLP 64-64 for the policy and the value function; SAC with ``algorithm="sac"``)
is trained on
:class:`wadc.control.gym_env.WideAreaDampingEnv`: the adaptive critic's observation ([x(t), x(t-1)] scaled
as the critic scales it, and the newest frame's age; policies saved before the age was observed have
``frame_age`` false in their configuration and are run without it), its six channels at +-0.1 pu, its utility (eq. 19) as minus the reward, the
same PMU configuration (60 frames/s, 50 ms latency) and the same training disturbances. The budget is
counted in simulated seconds and defaults to what the adaptive critic's full pre-training simulates
(:func:`wadc.control.training.pretraining_simulated_seconds` of ``BUDGETS["full"]``: 1248 s, 74 880
PMU frames).

Weights never go through pickle: :func:`export_policy` writes the deterministic policy (the Gaussian's
mean, tanh-squashed for SAC: the actor's linear layers and the action head) as plain arrays in an ``.npz`` with a JSON
configuration inside (``config_json``); :meth:`SB3Controller.load` reads it with ``allow_pickle=False``,
checks format, shapes and finiteness, and runs the policy in numpy. Training needs stable-baselines3
(and torch); running a saved policy needs neither.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from wadc.control.acd import AGE_SCALE, GEN_CHANNELS, N_U, N_X, WIND_CHANNELS, ACDConfig, AdaptiveCriticWAC
from wadc.control.training import BUDGETS, pretraining_simulated_seconds
from wadc.errors import WeightsError
from wadc.measurements.pmu import PMUConfig, WideAreaState

FORMAT = "wadc-sb3-policy"
VERSION = 2              # 2: the configuration carries a checksum of itself and the arrays (1: none, still read)
ACTIVATIONS = {"tanh": np.tanh, "relu": lambda v: np.maximum(v, 0.0)}


def default_simulated_seconds(t_end: float = 8.0) -> float:
    """The adaptive critic's full pre-training budget, in simulated seconds (episodes of ``t_end``)."""
    return pretraining_simulated_seconds(**{**BUDGETS["full"], "t_end": t_end})


class SB3Controller:
    """A trained policy on WideAreaState objects, exactly as the environment presents the state."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], head: tuple[np.ndarray, np.ndarray],
                 config: dict):
        self.layers = [(np.asarray(W, dtype=float), np.asarray(b, dtype=float)) for W, b in layers]
        self.head = (np.asarray(head[0], dtype=float), np.asarray(head[1], dtype=float))
        self.config = dict(config)
        self.act_fn = ACTIVATIONS[self.config["activation"]]
        self.u_max = float(self.config["u_max"])
        self.channels = list(self.config["channels"])
        self._scaler = AdaptiveCriticWAC(ACDConfig(speed_scale=self.config["speed_scale"],
                                                   edot_scale=self.config["edot_scale"]))
        self.reset()

    def reset(self) -> None:
        self._x_prev = np.zeros(N_X)

    def fresh(self) -> "SB3Controller":
        return SB3Controller(self.layers, self.head, self.config)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic action in [-1, 1] for an environment observation."""
        h = np.asarray(obs, dtype=float)
        for W, b in self.layers:
            h = self.act_fn(W @ h + b)
        a = self.head[0] @ h + self.head[1]
        return np.tanh(a) if self.config.get("squash") == "tanh" else np.clip(a, -1.0, 1.0)

    def act(self, state: WideAreaState) -> np.ndarray:
        # the environment's observation: the scaled state now and at the previous control instant
        x = self._scaler.scale_x(state)
        obs = np.concatenate([x, self._x_prev])
        if self.config.get("frame_age", False):     # policies trained with the frame age in the observation
            obs = np.concatenate([obs, [min(state.age / AGE_SCALE, 5.0)]])
        self._x_prev = x
        return self.policy(obs) * self.u_max

    # -- weights ---------------------------------------------------------------------------------------
    def _arrays(self) -> dict[str, np.ndarray]:
        arrays = {}
        for i, (W, b) in enumerate(self.layers):
            arrays[f"layer{i}.W"], arrays[f"layer{i}.b"] = W, b
        arrays["head.W"], arrays["head.b"] = self.head
        return arrays

    def save(self, path: str | Path) -> Path:
        from wadc.io.weights import checksum_of
        from wadc.sim.results import atomic_write
        arrays = self._arrays()
        config = {**self.config, "version": VERSION}
        config["checksum"] = checksum_of(config, arrays)
        arrays["config_json"] = np.array(json.dumps(config))

        def write(tmp):
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        return atomic_write(Path(path), write)

    @classmethod
    def load(cls, path: str | Path) -> "SB3Controller":
        """Load a policy saved by :meth:`save` / :func:`train_sb3`; never executes code from the file."""
        from wadc.io.weights import open_npz
        path = Path(path)
        if not path.is_file():
            raise WeightsError(f"{path}: {'is a folder, not' if path.is_dir() else 'no such'} policy file")
        data = open_npz(path)
        with data:
            if "config_json" not in data.files:
                raise WeightsError(f"{path}: missing 'config_json' (not a policy saved by wadc)")
            try:
                cfg = json.loads(str(data["config_json"]))
            except (ValueError, TypeError) as exc:
                raise WeightsError(f"{path}: 'config_json' is not valid JSON ({exc})") from None
            if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
                raise WeightsError(f"{path}: config format is {cfg.get('format') if isinstance(cfg, dict) else cfg!r},"
                                   f" expected '{FORMAT}'")
            if cfg.get("version") not in (1, VERSION):
                raise WeightsError(f"{path}: policy format version {cfg.get('version')!r}, this wadc reads 1 and "
                                   f"{VERSION}")
            if cfg["version"] >= 2 and not isinstance(cfg.get("checksum"), str):
                raise WeightsError(f"{path}: config field 'checksum' missing or of the wrong type")
            for key, kind in (("hidden", list), ("activation", str), ("u_max", (int, float)),
                              ("channels", list), ("speed_scale", (int, float)), ("edot_scale", (int, float))):
                if not isinstance(cfg.get(key), kind):
                    raise WeightsError(f"{path}: config field '{key}' missing or of the wrong type")
            if cfg.get("squash", "none") not in ("none", "tanh"):
                raise WeightsError(f"{path}: squash '{cfg.get('squash')}' not one of none, tanh")
            if cfg["activation"] not in ACTIVATIONS:
                raise WeightsError(f"{path}: activation '{cfg['activation']}' not one of {', '.join(ACTIVATIONS)}")
            if cfg["channels"] != GEN_CHANNELS + WIND_CHANNELS:
                raise WeightsError(f"{path}: channels {cfg['channels']} are not the wide-area actuators "
                                   f"{GEN_CHANNELS + WIND_CHANNELS}")
            if not (math.isfinite(cfg["u_max"]) and 0 < cfg["u_max"] <= 1.0):
                raise WeightsError(f"{path}: u_max {cfg['u_max']} outside (0, 1] pu")
            if not isinstance(cfg.get("frame_age", False), bool):
                raise WeightsError(f"{path}: config field 'frame_age' must be true or false")
            sizes = [2 * N_X + int(cfg.get("frame_age", False))] + [int(h) for h in cfg["hidden"]]

            def array(name, shape):
                if name not in data.files:
                    raise WeightsError(f"{path}: missing array '{name}'")
                try:
                    arr = data[name]
                except ValueError as exc:        # object arrays need pickle: refused
                    raise WeightsError(f"{path}: array '{name}' is not a readable plain array ({exc})") from None
                if arr.shape != shape:
                    raise WeightsError(f"{path}: array '{name}' has shape {arr.shape}, expected {shape}")
                if arr.dtype.kind != "f" or not np.all(np.isfinite(arr)):
                    raise WeightsError(f"{path}: array '{name}' is not finite floating point")
                return arr
            layers = [(array(f"layer{i}.W", (sizes[i + 1], sizes[i])), array(f"layer{i}.b", (sizes[i + 1],)))
                      for i in range(len(sizes) - 1)]
            head = (array("head.W", (N_U, sizes[-1])), array("head.b", (N_U,)))
        policy = cls(layers, head, {k: v for k, v in cfg.items() if k != "checksum"})
        if cfg["version"] >= 2:
            from wadc.io.weights import checksum_of
            if checksum_of(cfg, policy._arrays()) != cfg["checksum"]:
                raise WeightsError(f"{path}: checksum mismatch (the file was damaged or edited after it was saved)")
        return policy


def export_policy(model, env, meta: dict | None = None) -> SB3Controller:
    """The deterministic policy of an SB3 PPO (Gaussian mean) or SAC (tanh of the mean) model with an MLP
    actor, as an :class:`SB3Controller`."""
    import torch

    policy = model.policy
    if hasattr(policy, "actor") and hasattr(policy.actor, "mu"):          # SAC: squashed Gaussian
        mods, last, squash = list(policy.actor.latent_pi), policy.actor.mu, "tanh"
    else:                                                                  # PPO: Gaussian on [-1, 1]
        mods, last, squash = list(policy.mlp_extractor.policy_net), policy.action_net, "none"
    linears = [m for m in mods if isinstance(m, torch.nn.Linear)]
    acts = {type(m).__name__ for m in mods if not isinstance(m, torch.nn.Linear)}
    names = {"Tanh": "tanh", "ReLU": "relu"}
    if len(acts) != 1 or next(iter(acts)) not in names:
        raise ValueError(f"cannot export an actor with activations {sorted(acts)}: only one of Tanh or ReLU")
    layers = [(m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()) for m in linears]
    head = (last.weight.detach().double().numpy().copy(), last.bias.detach().double().numpy().copy())
    cfg = {"format": FORMAT, "version": VERSION, "algorithm": type(model).__name__,
           "hidden": [int(W.shape[0]) for W, _ in layers], "activation": names[next(iter(acts))],
           "squash": squash, "u_max": float(env.config.u_max), "channels": list(env.channels),
           "speed_scale": float(env.config.speed_scale), "edot_scale": float(env.config.edot_scale),
           "frame_age": bool(getattr(env, "frame_age", False)), "pmu": {"rate": env.pmu.rate, "latency": env.pmu.latency}, **(meta or {})}
    return SB3Controller(layers, head, cfg)


def train_sb3(out_path: str | Path, seed: int = 0, simulated_seconds: float | None = None,
              progress: Callable[[float, float], None] | None = None, pmu: PMUConfig | None = None,
              t_end: float = 8.0, algorithm: str = "ppo") -> SB3Controller:
    """Train PPO or SAC on the damping environment for ``simulated_seconds`` (default: the adaptive critic's
    full pre-training budget), save the policy to ``out_path`` (.npz, no pickle) and return it.
    ``progress(simulated, total)`` is called after every rollout (PPO) or every episode (SAC)."""
    try:
        import torch
        import stable_baselines3
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError as exc:
        raise ImportError("the SB3 baseline needs stable-baselines3: pip install 'wadc[rl]'") from exc
    from wadc.control.gym_env import WideAreaDampingEnv

    if algorithm not in ("ppo", "sac"):
        raise ValueError(f"algorithm must be 'ppo' or 'sac', got {algorithm!r}")
    if simulated_seconds is None:
        simulated_seconds = default_simulated_seconds(t_end)
    if not (math.isfinite(simulated_seconds) and simulated_seconds > 0):
        raise ValueError(f"simulated_seconds must be a positive number, got {simulated_seconds}")
    env = WideAreaDampingEnv(t_end=t_end, pmu=pmu, seed=seed)
    frames = int(round(simulated_seconds * env.pmu.rate))
    torch.manual_seed(seed)
    if algorithm == "ppo":
        # whole rollouts of at most SB3's default 2048 steps that fit the budget (PPO only stops between
        # rollouts), and the mini-batch size closest to SB3's 64 that divides a rollout
        rollouts = max(1, math.ceil(frames / 2048))
        n_steps = max(2, frames // rollouts)
        steps = n_steps * rollouts
        batch = min((b for b in range(2, n_steps + 1) if n_steps % b == 0), key=lambda b: abs(b - 64))
        model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=batch, seed=seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": {"pi": [64, 64], "vf": [64, 64]}, "activation_fn": torch.nn.Tanh})
    else:
        # SB3's defaults but the network size (64-64 as PPO's) and a warm-up that fits small budgets
        steps = frames
        model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, learning_starts=min(1000, frames // 4),
                    policy_kwargs={"net_arch": [64, 64]})

    class Note(BaseCallback):
        def _on_step(self) -> bool:
            if progress is not None and algorithm == "sac" and any(self.locals.get("dones", [])):
                progress(self.num_timesteps / env.pmu.rate, steps / env.pmu.rate)
            return True

        def _on_rollout_end(self) -> None:
            if progress is not None and algorithm == "ppo":
                progress(self.num_timesteps / env.pmu.rate, steps / env.pmu.rate)

    model.learn(total_timesteps=steps, callback=Note())
    ctrl = export_policy(model, env, {"seed": seed, "simulated_seconds": model.num_timesteps / env.pmu.rate,
                                      "stable_baselines3": stable_baselines3.__version__,
                                      "torch": torch.__version__})
    ctrl.save(out_path)
    ctrl.model = model          # the live SB3 model, for checks; not saved
    return ctrl
