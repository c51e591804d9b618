"""A tour of the built-in body: pose it, print its joints, time the kernels, render it.

    python demos/body_tour.py --out out/body_tour [--arch auto|cuda|cpu] [--size 256x384]

Writes ``builtin_body.png`` (rest pose front and side, ±2σ of the first two shape components,
a posed body front and side) and one PNG per panel under ``--out``.
"""

import argparse
import pathlib
import sys
import time

import numpy as np


def pose_vector(model, rotations):
    """A (3K,) axis-angle pose from {joint name: axis-angle (3,)}; unnamed joints stay at rest."""
    pose = np.zeros((model.num_joints, 3))
    names = model.joint_names
    for name, aa in rotations.items():
        pose[names.index(name)] = aa
    return pose.reshape(-1)


def demo_pose(model):
    """Right arm raised, left arm forward, a step with the right leg (built-in CMU joint names)."""
    return pose_vector(model, {
        "RightArm": [0.0, 0.0, -1.9],      # about the forward axis: the right arm (at -x) goes up
        "RightForeArm": [0.0, -0.9, 0.0],
        "LeftArm": [-1.1, 0.0, 0.0],       # about the body's left axis: forward
        "RightUpLeg": [-0.7, 0.0, 0.0],
        "RightLeg": [1.0, 0.0, 0.0],
        "Spine1": [0.0, 0.3, 0.0],
        "Head": [0.2, -0.3, 0.0],
    })


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/body_tour")
    ap.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--size", default="256x384", help="panel size WxH in pixels")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    out_dir = pathlib.Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    import tifusion
    from tifusion.render import LookAtCamera, OfflineRenderer, RenderUnavailable, save_png

    tifusion.init(args.arch)
    t0 = time.perf_counter()
    model = tifusion.SMPLModel.builtin()
    print(f"built-in body: {model.num_vertices} vertices, {model.num_joints} joints, "
          f"{model.num_betas} shape components ({time.perf_counter() - t0:.2f} s to load)")

    rest = model.forward()
    height = rest.vertices[:, 1].max() - rest.vertices[:, 1].min()
    print(f"rest pose height {height:.3f} m")
    posed = model.forward(np.zeros(model.num_betas), demo_pose(model), np.zeros(3))
    print(f"\n{'joint':18s} {'parent':18s} {'rest (m)':>26s} {'posed (m)':>26s}")
    for j, name in enumerate(model.joint_names):
        p = model.parents[j]
        print(f"{name:18s} {(model.joint_names[p] if p >= 0 else '-'):18s} "
              f"{np.array2string(rest.joints[j], precision=3, suppress_small=True):>26s} "
              f"{np.array2string(posed.joints[j], precision=3, suppress_small=True):>26s}")

    jac = model.jacobians(np.zeros(model.num_betas), demo_pose(model), np.zeros(3))
    print(f"\nJacobians: d vertices / d pose {jac['pose'].shape}, / d betas {jac['betas'].shape}")

    panels = []
    specs = [("rest, front", np.zeros(model.num_betas), np.zeros(3 * model.num_joints), "front")]
    specs.append(("rest, side", np.zeros(model.num_betas), np.zeros(3 * model.num_joints), "side"))
    for b in range(2):
        for s in (-2.0, 2.0):
            beta = np.zeros(model.num_betas)
            beta[b] = s
            specs.append((f"beta{b} {s:+.0f} sd", beta, np.zeros(3 * model.num_joints), "front"))
    specs.append(("posed, front", np.zeros(model.num_betas), demo_pose(model), "front"))
    specs.append(("posed, side", np.zeros(model.num_betas), demo_pose(model), "side"))
    cams = {"front": LookAtCamera(eye=(0.0, -0.1, 4.2), target=(0.0, -0.1, 0.0), up=(0.0, 1.0, 0.0), fov_deg=30.0),
            "side": LookAtCamera(eye=(4.2, -0.1, 0.0), target=(0.0, -0.1, 0.0), up=(0.0, 1.0, 0.0), fov_deg=30.0)}
    try:
        renderer = OfflineRenderer(w, h, background=(1.0, 1.0, 1.0))
    except RenderUnavailable as exc:
        print(f"\nno offline rendering on this machine ({exc}); skipping the images")
        return 0
    import cv2

    with renderer:
        for i, (label, beta, pose, view) in enumerate(specs):
            o = model.forward(beta, pose, np.zeros(3))
            img = renderer.render_mesh(o.vertices, model.faces, camera=cams[view], normals=o.normals)
            img = np.ascontiguousarray(img)
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
            save_png(out_dir / f"panel_{i}.png", img)
            panels.append(img)
    grid = np.concatenate(panels, axis=1)
    save_png(out_dir / "builtin_body.png", grid)
    person = (grid < 250).any(axis=2).mean()
    print(f"\nwrote {len(panels)} panels and {out_dir / 'builtin_body.png'} ({grid.shape[1]}x{grid.shape[0]}, "
          f"{100 * person:.1f}% body pixels)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
