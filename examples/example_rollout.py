"""The smallest complete use of wamwarp: a state s_t, the policy π, one engine step, a render, a rerun recording.

    python examples/example_rollout.py [--out out/example_rollout.rrd] [--h 3] [--size 310x94] [--headless]

1. state: a short synthetic Newton street sequence (8 frames), lifted from its ground truth at the last frame
   (:func:`wamwarp.lift.lift_ground_truth_state`: static bank + object splats + trajectories + ego camera);
2. π: the shipped policy gives one h-frame SE(3) action per actor (ego included);
3. ``Engine.step`` moves the object splats and the ego camera h frames ahead (the input state is untouched);
4. ``wamwarp.render`` draws the predicted state at the predicted camera;
5. everything goes to a ``.rrd`` recording (:class:`wamwarp.viz.rerun_log.RolloutRecorder`).

Without ``--headless`` the rerun viewer is started on the recording at the end.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

import wamwarp
from wamwarp.data.synthetic import SynthConfig, generate_sequence
from wamwarp.lift import lift_ground_truth_state
from wamwarp.models.policy import load_default_policy, state_policy
from wamwarp.viz.rerun_log import RolloutRecorder


def rollout(out: Path, *, h: int = 3, width: int = 310, height: int = 94, seed: int = 0) -> dict:
    """Run the five steps above; returns a small summary (counts, image shape, the .rrd path)."""
    history = 8
    seq = generate_sequence(SynthConfig(frames=history, width=width, height=height, seed=seed))
    state = lift_ground_truth_state(seq, t=history - 1)          # s_t
    policy = state_policy(load_default_policy())                 # π(s_t, h) → {actor id: action [6]}
    engine = wamwarp.Engine()                                    # rigid transport (W's initialisation)
    actions = policy(state, h)
    next_state = engine.step(state, actions, h=h)
    image = wamwarp.render(next_state.gaussians(), next_state.camera_at()).rgb.detach().cpu().numpy()

    with RolloutRecorder(out) as rec:
        rec.set_time(state.frame, 0)
        rec.log_gaussians("world/static", state.static, static=True)
        rec.log_camera("world/cameras/observed", state.camera.K, width, height, state.world_from_cam,
                       seq.rgb[state.frame])
        rec.set_time(next_state.frame, h)
        for o in next_state.objects:
            rec.log_gaussians(f"world/objects/{o.id}", next_state.dynamic.subset(
                np.arange(o.splat_start, o.splat_start + o.splat_count)))
        rec.log_camera("world/cameras/predicted", state.camera.K, width, height, next_state.world_from_cam,
                       np.clip(image, 0, 1))
        rec.log_image("images/wamwarp", np.clip(image, 0, 1))
    return {"frame": int(state.frame), "next_frame": int(round(next_state.frame)), "objects": len(state.objects),
            "actions": len(actions), "splats": state.gaussians().count, "image": list(image.shape), "rrd": str(out)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--out", type=Path, default=Path("out/example_rollout.rrd"), help="the .rrd file to write")
    p.add_argument("--h", type=int, default=3, help="horizon in frames (default 3)")
    p.add_argument("--size", default="310x94", help="image size WxH (default 310x94)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--headless", action="store_true", help="only write the recording; do not start the viewer")
    args = p.parse_args(argv)
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        p.error(f"--size: expected WxH such as 310x94, got {args.size!r}")
    if args.h < 1:
        p.error(f"--h: need a horizon of at least 1 frame, got {args.h}")
    summary = rollout(args.out, h=args.h, width=width, height=height, seed=args.seed)
    print(f"frame {summary['frame']} → {summary['next_frame']}: {summary['objects']} objects, "
          f"{summary['actions']} actions, {summary['splats']} splats, image {summary['image']}; wrote {args.out}")
    if not args.headless:
        subprocess.Popen([sys.executable, "-m", "rerun", str(args.out)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
