"""Environments on a Ray cluster behind stable-baselines3's ``VecEnv`` interface.

When one machine is too small for the rollouts, ``actnet train-jointed --ray ADDRESS`` steps
each environment in a Ray actor (one CPU each) anywhere on the cluster, while PPO's updates
stay in the driver. Stepping follows SB3's ``DummyVecEnv`` exactly (the same seeds give the
same episodes): a finished episode's last observation goes into its info as
``terminal_observation``, ``TimeLimit.truncated`` says whether it was cut rather than ended,
and the environment resets at once.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv


def init_ray(address: str) -> bool:
    """Connect to Ray (``local``: start an instance here; ``auto`` or an address: a running
    cluster), unless already connected; returns whether this call connected."""
    import ray

    if ray.is_initialized():
        return False
    ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    return True


class _EnvWorker:
    """One environment, stepped as :class:`RayVecEnv` asks (runs inside a Ray actor)."""

    def __init__(self, factory: Callable) -> None:
        self.env = factory()

    def spaces(self):
        return self.env.observation_space, self.env.action_space

    def reset(self, seed: int | None, options: dict) -> tuple[np.ndarray, dict]:
        return self.env.reset(seed=seed, **({"options": options} if options else {}))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, dict, dict | None]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["TimeLimit.truncated"] = truncated and not terminated
        reset_info = None
        if terminated or truncated:
            info["terminal_observation"] = obs
            obs, reset_info = self.env.reset()
        return obs, float(reward), bool(terminated or truncated), info, reset_info

    def get_attr(self, name: str) -> Any:
        return self.env.get_wrapper_attr(name)

    def set_attr(self, name: str, value: Any) -> None:
        setattr(self.env, name, value)

    def call(self, name: str, args, kwargs) -> Any:
        return self.env.get_wrapper_attr(name)(*args, **kwargs)

    def is_wrapped(self, wrapper_class) -> bool:
        from stable_baselines3.common.env_util import is_wrapped

        return is_wrapped(self.env, wrapper_class)


class RayVecEnv(VecEnv):
    """``len(env_fns)`` environments, each in a Ray actor of one CPU.

    Args:
        env_fns: picklable callables that build one environment each.
        address: where Ray runs (see :func:`init_ray`); ignored when Ray is connected.
    """

    def __init__(self, env_fns: list[Callable], address: str = "local") -> None:
        import ray

        self._started = init_ray(address)
        self.workers: list = []
        try:
            cpus = ray.cluster_resources().get("CPU", 0)
            if len(env_fns) > cpus:
                raise ValueError(f"{len(env_fns)} environments need as many CPUs (one actor each); the Ray cluster at {address!r} has {cpus:g}")
            remote = ray.remote(num_cpus=1)(_EnvWorker)
            self.workers = [remote.remote(fn) for fn in env_fns]
            observation_space, action_space = ray.get(self.workers[0].spaces.remote())
            super().__init__(len(env_fns), observation_space, action_space)
        except BaseException:
            self.close()
            raise
        self._pending: list | None = None

    def reset(self):
        import ray

        results = ray.get([w.reset.remote(self._seeds[i], self._options[i]) for i, w in enumerate(self.workers)])
        self.reset_infos = [info for _, info in results]
        self._reset_seeds()
        self._reset_options()
        return np.stack([obs for obs, _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        self._pending = [w.step.remote(a) for w, a in zip(self.workers, actions)]

    def step_wait(self):
        import ray

        results = ray.get(self._pending)
        self._pending = None
        for i, (*_, reset_info) in enumerate(results):
            if reset_info is not None:
                self.reset_infos[i] = reset_info
        obs, rewards, dones, infos, _ = zip(*results)
        return np.stack(obs), np.asarray(rewards, np.float32), np.asarray(dones, bool), list(infos)

    def close(self) -> None:
        import ray

        for w in self.workers:
            ray.kill(w)
        self.workers = []
        if self._started:
            ray.shutdown()
            self._started = False

    def _workers(self, indices) -> list:
        return [self.workers[i] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list:
        import ray

        return ray.get([w.get_attr.remote(attr_name) for w in self._workers(indices)])

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        import ray

        ray.get([w.set_attr.remote(attr_name, value) for w in self._workers(indices)])

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        import ray

        return ray.get([w.call.remote(method_name, method_args, method_kwargs) for w in self._workers(indices)])

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        import ray

        return ray.get([w.is_wrapped.remote(wrapper_class) for w in self._workers(indices)])
