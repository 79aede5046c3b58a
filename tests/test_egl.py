"""dtlib.core.egl: importing torchvision after a MuJoCo EGL context no longer crashes the process."""

import subprocess
import sys
import textwrap


def test_torchvision_after_an_egl_context_survives():
    code = textwrap.dedent("""
        from dtlib.core import egl
        egl.preload()
        import mujoco
        m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom type="box" size=".1 .1 .1"/></worldbody></mujoco>')
        r = mujoco.Renderer(m, 16, 16)
        d = mujoco.MjData(m)
        r.update_scene(d)
        r.render()
        import torchvision  # noqa: F401
        print("alive")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0 and "alive" in out.stdout, out.stderr[-2000:]
