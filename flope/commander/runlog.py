"""The run log (JSON + small images, written atomically) and its 3D viewer (viser).

Log folder: ``run.json`` (config, per-frame records: time, arm, state, joints, arm polyline,
camera pose, measurements; map snapshots with covariances; attempts; events) and
``frames/NNNNN.jpg`` (every ``image_every``-th eye-in-hand RGB frame).

``view_run_log(folder)`` opens a viser page: the plant (subsampled Gaussians), the flower
map (spheres of 3σ radius, facing arrows; green = pollinated), the true flowers, and the
robot arms and camera frusta (with their images) at the frame chosen by a slider.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io_utils import atomic_path, read_json, write_json_atomic


class RunLog:
    def __init__(self, folder: str | Path, image_every: int = 5):
        self.folder = Path(folder)
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        self.image_every = image_every
        self.records: list[dict] = []

    def frame(self, frame, measurements, fmap, arm) -> None:
        import cv2

        k = len(self.records)
        img = None
        if k % self.image_every == 0:
            img = f"frames/{k:05d}.jpg"
            with atomic_path(self.folder / img) as tmp:
                cv2.imwrite(str(tmp), frame.rgb[..., ::-1])
        self.records.append({
            "t": frame.t, "arm": arm.name, "q": arm.q.tolist(), "links": arm.link_points().tolist(),
            "world_from_camera": frame.world_from_camera.tolist(), "image": img,
            "K": frame.K.tolist(), "size": [frame.camera.width, frame.camera.height],
            "measurements": [{"p": np.asarray(m.position_world).tolist(), "n": np.asarray(m.R_world_flower)[:, 2].tolist(),
                              "depth_valid": bool(m.depth_valid)} for m in measurements],
            "map": [{"id": t.id, "p": t.position_world.tolist(), "n": t.facing_world.tolist(), "sigma_p": t.sigma_p_m,
                     "sigma_r": t.sigma_r_rad, "status": t.status, "pollinated": t.pollinated} for t in fmap.active()],
        })

    def finish(self, header: dict, summary: dict) -> Path:
        path = self.folder / "run.json"
        write_json_atomic(path, {"format": "flope.run_log/1", **header, "summary": summary, "frames": self.records},
                          indent=None)
        return path


def view_run_log(folder: str | Path, port: int = 8080, max_splats: int = 60000, block: bool = True):
    """Serve the run log in a viser page (http://localhost:PORT). Returns the server."""
    import viser

    from ..scene import load_scene

    folder = Path(folder)
    log = read_json(folder / "run.json")
    server = viser.ViserServer(port=port, label="flope pollinate run", verbose=False)
    scene_path = log.get("scene")
    if scene_path and Path(scene_path).exists():
        sc = load_scene(scene_path)
        g = sc.gaussians
        idx = np.random.default_rng(0).permutation(len(g))[:max_splats]
        lo, hi = sc.bounds()
        keep = idx[np.all((g.means[idx] >= lo - 0.1) & (g.means[idx] <= hi + 0.1), axis=1)]
        server.scene.add_point_cloud("/plant", points=g.means[keep], colors=(g.rgb_dc[keep] * 255).astype(np.uint8),
                                     point_size=0.004)
        for f in sc.flowers:
            server.scene.add_icosphere(f"/truth/{f.id}", radius=0.004, color=(255, 0, 255), position=tuple(f.position_world))
    frames = log["frames"]
    slider = server.gui.add_slider("frame", min=0, max=max(1, len(frames) - 1), step=1,
                                   initial_value=max(0, len(frames) - 1))
    handles: list = []

    def show(k: int) -> None:
        for h in handles:
            h.remove()
        handles.clear()
        if not frames:
            return
        fr = frames[min(k, len(frames) - 1)]
        for tr in fr["map"]:
            col = (0, 200, 0) if tr["pollinated"] else ((255, 200, 0) if tr["status"] == "confirmed" else (150, 150, 150))
            handles.append(server.scene.add_icosphere(f"/map/{tr['id']}", radius=max(0.003, 3 * tr["sigma_p"]),
                                                      color=col, opacity=0.5, position=tuple(tr["p"])))
            p, n = np.asarray(tr["p"]), np.asarray(tr["n"])
            handles.append(server.scene.add_spline_catmull_rom(f"/map/{tr['id']}/facing", points=np.stack([p, p + 0.04 * n]),
                                                               color=(0, 0, 255), thickness=0.002, tension=0.0))
        last = {}
        for r in frames[: k + 1]:
            last[r["arm"]] = r
        for name, r in last.items():
            handles.append(server.scene.add_spline_catmull_rom(f"/arms/{name}", points=np.asarray(r["links"]),
                                                               color=(60, 60, 60), thickness=0.02, tension=0.0))
            T = np.asarray(r["world_from_camera"])
            from scipy.spatial.transform import Rotation
            q = Rotation.from_matrix(T[:3, :3]).as_quat()[[3, 0, 1, 2]]
            w, h = r["size"]
            fy = r["K"][1][1]
            img = None
            if r["image"] and (folder / r["image"]).exists():
                import cv2
                img = cv2.imread(str(folder / r["image"]))[..., ::-1]
            handles.append(server.scene.add_camera_frustum(f"/arms/{name}/camera", fov=float(2 * np.arctan(h / 2 / fy)),
                                                           aspect=w / h, scale=0.05, wxyz=q, position=T[:3, 3], image=img))

    slider.on_update(lambda _: show(int(slider.value)))
    show(len(frames) - 1)
    if block:
        import time
        while True:
            time.sleep(1.0)
    return server
