"""Several browsers at once (``limloc view``): a session each, with its own reference, controls and
panel over the shared model; every client keeps getting its redraws, one client's error shows in its
own panel only, memory stays bounded over 1,000 control events, and the server listens on loopback
only. The clients are viser websocket clients on loopback (limloc_viewer.page.LoopbackClient)."""

from __future__ import annotations

import gc
import socket
import threading

import pytest

from limloc_viewer.app import Viewer
from limloc_viewer.page import LoopbackClient, wait_until

CLIENTS = 6
EVENTS = 1000
RSS_GROWTH_MB = 200


def rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS in /proc/self/status")


@pytest.fixture(scope="module")
def viewer(demo_dataset, tmp_path_factory, free_port):
    v = Viewer(demo_dataset, port=free_port(), prepare=False, build_map=False,
               cache_dir=tmp_path_factory.mktemp("cache"))
    yield v
    v.stop()


@pytest.fixture(scope="module")
def clients(viewer):
    cs = [LoopbackClient(viewer.url) for _ in range(CLIENTS)]
    wait_until(lambda: len(viewer.sessions) == CLIENTS, 180, f"{CLIENTS} sessions")
    yield cs
    for c in cs:
        c.close()


def sessions_of(viewer):
    return [viewer.sessions[k] for k in sorted(viewer.sessions)]


def in_parallel(fns) -> None:
    errors = []

    def run(fn):
        try:
            fn()
        except BaseException as e:  # re-raised below, in the test's thread
            errors.append(e)

    threads = [threading.Thread(target=run, args=(fn,)) for fn in fns]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert not errors, errors


def test_every_client_has_its_own_session(viewer, clients):
    sessions = sessions_of(viewer)
    assert len(sessions) == CLIENTS and len({id(s.gui) for s in sessions}) == CLIENTS
    refs = list(viewer.model.refs)
    before = [c.bytes for c in clients]

    def edit(i, s):
        def go():
            s.gui.reference.value = refs[i + 1]
            s.gui.s_max.value = round(float(viewer.model.map_config.visibility.s_max) + 0.5 * i, 1)
            s.sync()
        return go

    in_parallel([edit(i, s) for i, s in enumerate(sessions)])
    for i, s in enumerate(sessions):
        assert s.state.view.name == refs[i + 1]
        assert s.state.view.config.visibility.s_max == pytest.approx(s.gui.s_max.value)
        assert s.gui.reference.value == refs[i + 1]
    # Each client got its own redraw (a new reference's points, panel and inspector).
    wait_until(lambda: all(c.bytes > b + 10_000 for c, b in zip(clients, before)), 60, "every client's redraw")


def test_an_error_shows_in_its_own_panel_only(viewer, clients):
    sessions = sessions_of(viewer)
    bad = sessions[0]
    bad.gui.s_min.value, bad.gui.s_max.value = 6.0, 3.0  # an invalid shell
    in_parallel([s.sync for s in sessions])
    assert any("s_min" in m for m in bad.state.messages) and "⚠" in bad.gui.status.content
    for s in sessions[1:]:
        assert s.state.messages == [] and "⚠" not in s.gui.status.content
    cfg = viewer.model.map_config.visibility
    bad.gui.s_min.value, bad.gui.s_max.value = cfg.s_min, cfg.s_max
    bad.sync()
    assert bad.state.messages == []


def test_memory_stays_bounded_and_every_client_keeps_getting_redraws(viewer, clients):
    sessions = sessions_of(viewer)
    cfg = viewer.model.map_config
    layers = ["photo", "virtual depth"]
    gc.collect()
    start = rss_mb()
    before = [c.bytes for c in clients]

    def drag(i, s):
        # A user at work: the blend slider dragged, keypoints picked, the layer switched, and now
        # and then the shell radius moved and back (a recompute each time).
        def go():
            n = len(s.state.view.features)
            for k in range(i, EVENTS, CLIENTS):
                step = k // CLIENTS
                if step % 10 == 9:
                    s.gui.s_max.value = float(cfg.visibility.s_max) + (0.5 if step % 20 == 9 else 0.0)
                elif step % 3 == 0:
                    s.gui.blend.value = (step % 10) / 10
                elif step % 3 == 1:
                    s.gui.keypoint.value = (7 * step) % n
                else:
                    s.gui.layer.value = layers[step % 2]
                s.request_sync()
        return go

    in_parallel([drag(i, s) for i, s in enumerate(sessions)])
    for s in sessions:
        s.sync()
    gc.collect()
    grown = rss_mb() - start
    assert grown <= RSS_GROWTH_MB, f"RSS grew {grown:.0f} MB over {EVENTS} events"
    assert all(s.state.messages == [] for s in sessions)
    wait_until(lambda: all(c.bytes > b for c, b in zip(clients, before)), 60, "redraws for every client")
    # Still serving: one more browser gets its own session, and a closed one takes its session with it.
    extra = LoopbackClient(viewer.url)
    wait_until(lambda: len(viewer.sessions) == CLIENTS + 1, 120, "a session for one more client")
    extra.close()
    wait_until(lambda: len(viewer.sessions) == CLIENTS, 60, "the closed client's session to go")


def non_loopback_address() -> str | None:
    """An IPv4 address of this machine other than loopback (the kernel's local routes)."""
    try:
        lines = open("/proc/net/fib_trie").read().splitlines()
    except OSError:
        return None
    for prev, line in zip(lines, lines[1:]):
        if "/32 host LOCAL" in line:
            addr = prev.strip().lstrip("|-+ ").strip()
            if addr and not addr.startswith("127."):
                return addr
    return None


def reachable(addr: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(5)
        return s.connect_ex((addr, port)) == 0


def test_listens_on_loopback_only_unless_told(viewer, demo_dataset, tmp_path, free_port):
    assert viewer.server.get_host() == "127.0.0.1"
    addr = non_loopback_address()
    if addr is None:
        pytest.skip("this machine has no non-loopback IPv4 address")
    assert reachable("127.0.0.1", viewer.server.get_port())
    assert not reachable(addr, viewer.server.get_port())
    everywhere = Viewer(demo_dataset, host="0.0.0.0", port=free_port(), prepare=False, build_map=False,
                        cache_dir=tmp_path)
    try:
        assert reachable(addr, everywhere.server.get_port())
    finally:
        everywhere.stop()
