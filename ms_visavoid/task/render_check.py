"""Check that SAPIEN can render here, and say how to fix it when it cannot.

``python -m ms_visavoid.task.render_check`` prints the device SAPIEN renders with (exit 0) or the fix (exit 1).
"""

from __future__ import annotations

import functools
import sys

CAMERA_OBS_MODES = ("sensor_data", "rgb", "depth", "segmentation", "rgbd", "albedo", "normal", "position", "pointcloud")

FIX = (
    "SAPIEN found no Vulkan device to render the camera with. On a machine without a GPU install Mesa's "
    "CPU Vulkan driver (lavapipe), version >= 24.3: run scripts/setup.sh (as root it installs it; on Debian 12 "
    "from bookworm-backports: apt-get install -t bookworm-backports mesa-vulkan-drivers; on Debian 13 or "
    "Ubuntu 24.10+: apt-get install mesa-vulkan-drivers). obs_mode='state' needs no renderer."
)


class RendererUnavailableError(RuntimeError):
    """SAPIEN cannot create a render device; the message names the fix."""


@functools.cache
def probe(device: str = "cpu") -> tuple[bool, str]:
    """Try to create a SAPIEN render system on ``device``; (works, device summary or SAPIEN's error)."""
    import sapien

    try:
        sapien.render.RenderSystem(device)
    except RuntimeError as e:
        return False, str(e)
    return True, sapien.render.get_device_summary()


def renderer_available() -> bool:
    """Whether SAPIEN can render here (a GPU, or a CPU Vulkan driver)."""
    import torch

    return torch.cuda.is_available() or probe("cpu")[0]


def require_renderer(render_backend: str | None = None) -> None:
    """Raise ``RendererUnavailableError`` with the fix when SAPIEN cannot render on ``render_backend``."""
    import torch

    if render_backend in (None, "cpu", "sapien_cpu") and not torch.cuda.is_available():
        ok, detail = probe("cpu")
        if not ok:
            raise RendererUnavailableError(f"{FIX}\n(SAPIEN said: {detail})")


def main(argv: list[str] | None = None) -> int:
    quiet = "--quiet" in (argv if argv is not None else sys.argv[1:])
    ok, detail = probe("cpu")
    if not quiet:
        print(("SAPIEN renders on the CPU:\n" + detail) if ok else f"{FIX}\n(SAPIEN said: {detail})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
