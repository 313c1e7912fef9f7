"""A GIF of the route follower driving a roundabout or intersection map with traffic.

``python -m envs.junction.demo --scenario roundabout --map-id 0 --out docs/junction/roundabout.gif``
resets until the episode is on the requested bank map, drives ``drivers.pure_pursuit_action``
with a crude gap keeper (full brake while a vehicle is less than 12 m ahead within 2.5 m of
the ego's axis: it shows the maps and the traffic, it is not a policy), and writes every
``--every``-th ``JunctionEnv.render_rgb`` frame. It prints how the episode ended.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import envs
from envs.junction import drivers
from envs.render import write_episode_gif


@dataclasses.dataclass
class Args:
    """Drive one bank map with the scripted route follower and write a GIF."""

    scenario: str = "roundabout"
    """"roundabout" or "intersection"."""
    map_id: int = 0
    """Bank map to drive (0 to 4 in the default bank)."""
    seed: int = 0
    """Seed of the episode keys (traffic)."""
    steps: int = 600
    """Simulation steps (0.1 s each) at most."""
    every: int = 2
    """Keep every n-th frame."""
    size_px: int = 320
    """Frame side in pixels (0.3125 m/px over 100 m)."""
    out: str = "docs/junction/roundabout.gif"
    """Output GIF."""


def main(args: Args) -> None:
    env, params = envs.make(args.scenario)
    if not 0 <= args.map_id < env.config.num_maps:
        raise SystemExit(f"--map-id must be in [0, {env.config.num_maps}), got {args.map_id}.")
    paths = drivers.route_paths(env)
    key = jax.random.key(args.seed)
    reset = jax.jit(env.reset_state)
    for i in range(1000):
        state = reset(jax.random.fold_in(key, i), params)
        if int(state.map_id) == args.map_id:
            break
    else:
        raise SystemExit(f"no reset drew map {args.map_id} in 1000 tries")
    mpp = 100.0 / args.size_px

    @jax.jit
    def advance(k, st):
        action = drivers.pure_pursuit_action(env, paths, st)
        ego, tr = st.ego, st.traffic
        dx, dy = tr.x - ego.x, tr.y - ego.y
        ahead = jnp.cos(ego.heading) * dx + jnp.sin(ego.heading) * dy
        side = -jnp.sin(ego.heading) * dx + jnp.cos(ego.heading) * dy
        blocked = jnp.any(tr.valid & (ahead > 0.0) & (ahead < 12.0) & (jnp.abs(side) < 2.5))
        action = action.at[1].set(jnp.where(blocked, -1.0, action[1]))
        st, *_ = env.transition(
            k, st, lambda e: envs.ego.bicycle_step(env.config, e, action), params
        )
        return st, env.render_rgb(st, size_px=args.size_px, meters_per_px=mpp)

    frames = [np.asarray(env.render_rgb(state, size_px=args.size_px, meters_per_px=mpp))]
    for t in range(args.steps):
        state, frame = advance(jax.random.fold_in(key, 10_000 + t), state)
        if t % args.every == 0:
            frames.append(np.asarray(frame))
        if bool(state.done):
            break
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    write_episode_gif(frames, args.out, fps=10.0 / args.every)
    ended = {k: bool(getattr(state, k)) for k in ("arrived", "crashed", "out_of_road")}
    print(
        f"{args.scenario} map {args.map_id}: {int(state.step)} steps, {ended}, "
        f"{len(frames)} frames -> {args.out}"
    )


if __name__ == "__main__":
    main(tyro.cli(Args))
