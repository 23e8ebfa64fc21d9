"""`ngp view --host 0.0.0.0` (issue 31, item 17): a viewer bound beyond this machine's loopback
warns, in one line, that the model is served to the network, and prints the addresses other
machines reach it at, not localhost; one bound to loopback says nothing more than its address."""

from __future__ import annotations

import re
import urllib.request

from viewer_support import StandInScene, StandInTask, make_rig

from ngpkit.commands.view import start_viewer
from ngpkit.viewer.app import exposure, machine_addresses

LOCAL_NAMES = ("localhost", "127.0.0.1", "[::1]")


def test_every_interface_warns_and_prints_reachable_addresses(tmp_path, capsys):
    viewer = start_viewer(StandInTask(), StandInScene(make_rig()), "0.0.0.0", 0, tmp_path / "run")
    try:
        out, err = capsys.readouterr()
        warnings = [line for line in err.splitlines() if line.startswith("warning: ")]
        assert len(warnings) == 1 and "every network interface" in warnings[0] and "--host 127.0.0.1" in warnings[0]
        found = re.search(r"^viewer: (http://(\S+?):(\d+)/)", out, re.M)
        assert found is not None, out
        url, host = found.group(1), found.group(2).strip("[]")
        assert host not in LOCAL_NAMES and host in machine_addresses(), out
        with urllib.request.urlopen(url, timeout=30) as page:  # the printed address serves the viewer
            assert page.status == 200
    finally:
        viewer.stop()


def test_loopback_prints_its_address_without_a_warning(tmp_path, capsys):
    viewer = start_viewer(StandInTask(), StandInScene(make_rig()), "127.0.0.1", 0, tmp_path / "run")
    try:
        out, err = capsys.readouterr()
        assert "warning" not in err and re.search(r"^viewer: http://127\.0\.0\.1:\d+/$", out, re.M), (out, err)
    finally:
        viewer.stop()
    assert exposure("localhost") is None and exposure("::1") is None
    assert "beyond this machine" in exposure("192.0.2.10")
