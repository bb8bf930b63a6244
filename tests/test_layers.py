"""The layers at run time: what the import-linter contracts (pyproject.toml) state statically.

A process that builds the HTTP app's modules, validates scenes and job documents, estimates
their cost and schedules renders loads no OpenCL; only making a renderer does.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120
    )


def test_the_service_modules_load_no_opencl_until_a_renderer_is_made() -> None:
    r = _run(
        """
        import sys
        import isomarch.server.app, isomarch.server.api.jobs, isomarch.server.api.render
        import isomarch.server.jobs.farm, isomarch.server.jobs.embedded
        from isomarch.server.render.estimate import estimate
        from isomarch.server.render.scene import Scene
        from isomarch.server.render.scheduler import Scheduler
        from isomarch.server.jobs.manager import frame_spec
        scene = Scene.model_validate({
            "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7},
            "field": {"falloff": "soft", "threshold": 0.3},
            "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40,
                       "width": 8, "height": 6}})
        assert estimate(scene).cells_dense > 0
        assert "IM_FALLOFF" in frame_spec(scene)
        print("pyopencl" in sys.modules)
        from isomarch.server.render.engine import Renderer
        print("pyopencl" in sys.modules)
        """
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True"]


def test_the_client_loads_nothing_of_the_server() -> None:
    r = _run(
        """
        import sys
        import isomarch.client.cli
        print(sorted(m for m in sys.modules if m.startswith(("isomarch.server", "pyopencl"))))
        """
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
