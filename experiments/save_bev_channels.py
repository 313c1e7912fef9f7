"""Save the five BEV channels of a highway scene as one PNG (as the paper's Fig. 4).

    python -m experiments.save_bev_channels --out bev.png [--seed 0 --steps 30]

Resets the highway env with the BEV observation, drives ``--steps`` control steps (accelerating
through a gentle lane change to the left, so the ego-history dots show a curve), and writes the
last observation. With
``--rgb-out`` it also writes the ``render_rgb`` frame of the same scene.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import render


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bev.png", help="output PNG of the five channels")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of reset and steps")
    parser.add_argument("--steps", type=int, default=30, help="control steps of 0.1 s to drive")
    parser.add_argument("--size", type=int, default=200, help="BEV side in pixels")
    parser.add_argument(
        "--original-quirks",
        action="store_true",
        help="draw the ego history at 4 px/m and omit the ego body, as the original does",
    )
    parser.add_argument("--rgb-out", default=None, help="also save the RGB frame here (PNG)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be an integer >= 1, got {args.steps}.")
    if not 0 <= args.seed < 2**31:
        parser.error(f"--seed must be an integer in [0, 2**31 - 1], got {args.seed}.")

    bev = {"size_px": args.size}
    if args.original_quirks:
        bev.update(ego_history_px_per_m=4.0, draw_ego=False)
    try:
        env, params = envs.make("highway", observation="bev", bev=bev)
    except ValueError as err:  # e.g. --size below 8 px
        parser.error(str(err))
    key, reset_key = jax.random.split(jax.random.PRNGKey(args.seed))
    obs, state = jax.jit(env.reset)(reset_key, params)
    step = jax.jit(env.step)
    for i in range(args.steps):
        key, step_key = jax.random.split(key)
        # [steer, accel] in [-1, 1]: steer left for the first third, back for the second.
        steer = 0.06 if 3 * i < args.steps else (-0.06 if 3 * i < 2 * args.steps else 0.0)
        action = jnp.array([steer, 0.8], jnp.float32)
        obs, state, _, terminated, truncated, _ = step(step_key, state, action, params)
        if bool(terminated | truncated):
            print(f"episode ended at step {i + 1}")
            break
    obs = np.asarray(obs)
    render.bev_channels_png(obs, args.out, title=f"seed {args.seed}, step {i + 1}")
    print(f"wrote {args.out}: BEV {obs.shape} {obs.dtype}")
    if args.rgb_out:
        import imageio.v3 as iio

        frame = jax.jit(lambda s: render.render_rgb(env.config, s))(state)
        iio.imwrite(args.rgb_out, np.asarray(frame))
        print(f"wrote {args.rgb_out}: RGB {frame.shape}")


if __name__ == "__main__":
    main()
