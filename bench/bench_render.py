"""Bare render time per frame (no optics effects) for EGL and TinyRenderer at two resolutions."""

from __future__ import annotations

import time

from sim.render import Renderer, default_cameras, egl_available, orbit_camera
from sim.world import PybulletWorld, WorldConfig

RESOLUTIONS = ((640, 480), (320, 240))
FRAMES = 30


def bench(backend: str) -> None:
    with PybulletWorld(WorldConfig(renderer=backend)) as world:  # type: ignore[arg-type]
        base = default_cameras()[0]
        cameras = [orbit_camera(f"{w}x{h}", base.look_at_mm, 1500.0, -55.0, 25.0, width=w,
                                height=h) for w, h in RESOLUTIONS]
        renderer = Renderer(world.client, cameras, world.render_backend)
        for cam in cameras:
            for _ in range(3):  # the first EGL frames pay for buffer set-up
                renderer.render_bare(cam.name)
            start = time.perf_counter()
            for _ in range(FRAMES):
                renderer.render_bare(cam.name)
            ms = (time.perf_counter() - start) / FRAMES * 1e3
            print(f"{world.render_backend:5s} {cam.name:8s} {ms:7.1f} ms/frame")


def main() -> None:
    backends = ["egl", "tiny"] if egl_available() else ["tiny"]
    if "egl" not in backends:
        print("EGL not available here: TinyRenderer only")
    for backend in backends:
        bench(backend)


if __name__ == "__main__":
    main()
