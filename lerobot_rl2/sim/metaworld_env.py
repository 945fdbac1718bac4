"""LeRobot's ``MetaworldEnv`` with metaworld patched for MuJoCo 4 (see :mod:`lerobot_rl2.sim.metaworld`).

A module of its own because importing it imports Meta-World: a process that unpickles one of these envs (an async
``lerobot-eval`` worker) imports this module, and with it the fix.
"""

import weakref
from typing import Any

import numpy as np
from lerobot.envs.metaworld import MetaworldEnv as _LeRobotMetaworldEnv

from lerobot_rl2.sim.metaworld import check_render_every, patch_metaworld, render_every_from_environ

patch_metaworld()


class MetaworldEnv(_LeRobotMetaworldEnv):
    """LeRobot's Meta-World env. Four differences:

    - it runs on MuJoCo 4;
    - ``render()`` (``lerobot-eval``'s videos) returns the frame of the last observation instead of rendering the
      same camera of the same state a second time (the same pixels, at half the cost of a step: rendering is most
      of it on a CPU);
    - with ``render_every=k`` (default: ``LEROBOT_RL2_METAWORLD_RENDER_EVERY`` of the environment, else 1) the
      camera is rendered at steps 0, k, 2k, ... of an episode only, and the observations between carry the last
      frame rendered. A policy that replans every k steps and reads the image only when it replans
      (``--policy.n_action_steps=k``: rl2's modes, LeRobot's chunked policies) then runs the same episodes with a
      k-th of the rendering, which is almost all of a step's time (the physics is under 1 ms). Frames that every
      step keeps (demos, ``--keep_images``) need k = 1;
    - its frames do not depend on the other MuJoCo envs of the process: it renders in its own GL context (made
      current at each render) and ``close()`` frees its GL objects in that context (:func:`free_render_contexts`).
    """

    _last_frame: np.ndarray | None = None

    def __init__(self, *args: Any, render_every: int | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        every = render_every_from_environ() if render_every is None else render_every
        self.render_every = check_render_every(every, "render_every")
        self._since_reset = 0  # steps since the episode's reset
        self._camera: np.ndarray | None = None  # the inner env's last render

    def _ensure_env(self) -> None:
        created = self._env is None
        super()._ensure_env()
        if created:  # LeRobot's observation reads the inner env's render(): route it through _scheduled_render
            self._env.render = _ScheduledRender(self)

    def _scheduled_render(self) -> np.ndarray:
        """The inner env's camera, rendered when the step is due (or nothing is rendered yet), else its last one."""
        if self._camera is None or self._since_reset % self.render_every == 0:
            viewer = _viewers(self._env).get(self._env.render_mode)
            if viewer is not None:  # gymnasium makes it current only where one renderer has several viewers
                viewer.make_context_current()
            self._camera = type(self._env).render(self._env)
        return self._camera

    def reset(self, seed: int | None = None, **kwargs: Any) -> Any:
        self._since_reset = 0
        return super().reset(seed=seed, **kwargs)

    def step(self, action: np.ndarray) -> Any:
        self._since_reset += 1  # LeRobot's step resets the env itself when the episode ends (the count with it)
        return super().step(action)

    def _format_raw_obs(self, raw_obs: np.ndarray) -> Any:
        obs = super()._format_raw_obs(raw_obs)
        self._last_frame = obs["pixels"]
        return obs

    def render(self) -> np.ndarray:
        return super().render() if self._last_frame is None else self._last_frame.copy()

    def close(self) -> None:
        if self._env is not None:
            free_render_contexts(self._env)
        super().close()


class _ScheduledRender:
    """The inner env's ``render`` of a :class:`MetaworldEnv`. It holds that env weakly: the inner env holding it would
    make a reference cycle, and the env would then be freed by the garbage collector at some later time instead of
    when its last reference goes."""

    def __init__(self, env: MetaworldEnv):
        self._env = weakref.ref(env)

    def __call__(self) -> np.ndarray:
        env = self._env()
        if env is None:
            raise RuntimeError("the MetaworldEnv of this Meta-World env is gone: render through a live MetaworldEnv")
        return env._scheduled_render()


def _viewers(env: Any) -> dict[str, Any]:
    """gymnasium's offscreen viewers of a MuJoCo env, by render mode (none before its first render)."""
    return getattr(getattr(env, "mujoco_renderer", None), "_viewers", None) or {}


def free_render_contexts(env: Any) -> None:
    """Free the MuJoCo render contexts (``MjrContext``) of a gymnasium MuJoCo env's viewers, each while its own GL
    context is current. gymnasium's ``close()`` destroys a viewer's GL context and leaves its ``MjrContext`` to the
    garbage collector, which frees the context's GL objects in whatever GL context is current then: collected after
    another env has made its own context (a later ``lerobot-eval`` run in the same process), it deletes that env's
    framebuffer, and every frame the other env renders afterwards is black."""
    for viewer in list(_viewers(env).values()):
        con, gl = getattr(viewer, "con", None), getattr(viewer, "opengl_context", None)
        if con is not None and gl is not None:
            gl.make_current()
            con.free()
