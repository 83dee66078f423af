"""The work-arounds of ipens_plugin/compat.py against the stock behaviour they stand in for."""

import inspect
import subprocess
import sys

from command_helpers import BIN

from ipens_plugin.compat import frame_walk_stack


def _outer(depth: int):
    return _outer(depth - 1) if depth else (inspect.stack(), frame_walk_stack())


def test_frame_walk_stack_names_the_frames_inspect_stack_names():
    stock, walked = _outer(3)
    assert len(walked) == len(stock) > 5
    assert [(f.function, f.lineno, f.frame) for f in walked] == [(f.function, f.lineno, f.frame) for f in stock]
    assert [f.function for f in walked[:5]] == ["_outer"] * 4 + ["test_frame_walk_stack_names_the_frames_inspect_stack_names"]


def test_nerfstudio_still_offers_to_install_an_external_method():
    """Start-up builds the stubs silently through the frame walk; asking for one still prints how to install it."""
    probe = ("import nerfstudio.configs.method_configs as m, nerfstudio.configs.external_methods as e, types;"
             "print(isinstance(e.inspect, types.SimpleNamespace), 'nerfplayer-nerfacto' in m.all_methods)")
    started = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert started.returncode == 0 and started.stdout.split() == ["True", "True"], started.stderr[-2000:]
    asked = subprocess.run([str(BIN / "ns-train"), "nerfplayer-nerfacto"], capture_output=True, text=True,
                           stdin=subprocess.DEVNULL, timeout=300)
    assert asked.returncode == 0 and "To enable NeRFPlayer, you must install it first" in asked.stdout
