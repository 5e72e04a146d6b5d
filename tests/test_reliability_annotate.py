"""The annotation form's HTTP server does not let a slow or stalled client hold a connection open forever
(clients/annotate/server.py): a body that arrives slower than its Content-Length declares gets 408 and the
connection closed within BODY_TIMEOUT_S, and the server keeps serving everyone else."""

from __future__ import annotations

import http.client
import json
import socket
import time
from collections.abc import Iterator

import pytest

from clients.annotate.server import (
    BODY_TIMEOUT_S,
    IDLE_TIMEOUT_S,
    AnnotateServer,
    make_server,
    serve_in_thread,
)
from clients.annotate.session import Session


@pytest.fixture
def server(tmp_path) -> Iterator[AnnotateServer]:
    # A session that never reaches a scene server: the HTTP layer is what is under test (state still answers).
    session = Session(
        scene_endpoint="tcp://127.0.0.1:9", mesh_path=str(tmp_path / "none.ply"), out_path=tmp_path / "kp.json",
        out_arg="kp.json", root=tmp_path,
    )  # fmt: skip
    srv = make_server(session, "127.0.0.1", 0)
    serve_in_thread(srv)
    yield srv
    srv.shutdown()
    srv.server_close()


def _partial_post(port: int, declared: int, sent: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=BODY_TIMEOUT_S + 10)
    head = (
        f"POST /api/click HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {declared}\r\n\r\n"
    )
    s.sendall(head.encode() + sent)
    return s


def _read_until_closed(s: socket.socket) -> bytes:
    data = b""
    while chunk := s.recv(65536):
        data += chunk
    return data


def _state_ok(port: int) -> bool:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/api/state")
    r = conn.getresponse()
    ok = r.status == 200 and "keypoints" in json.loads(r.read())
    conn.close()
    return ok


def test_the_timeouts_are_a_few_seconds():
    assert 1 <= BODY_TIMEOUT_S <= 10 and BODY_TIMEOUT_S <= IDLE_TIMEOUT_S <= 120


def test_a_body_shorter_than_declared_gets_408_and_the_connection_closes(server):
    port = server.server_address[1]
    t0 = time.monotonic()
    s = _partial_post(port, declared=100, sent=b'{"u": 1.0, ')
    reply = _read_until_closed(s)  # returns when the server closes the connection
    elapsed = time.monotonic() - t0
    s.close()
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b"Connection: close" in reply
    assert BODY_TIMEOUT_S - 0.5 <= elapsed <= BODY_TIMEOUT_S + 3, elapsed
    assert _state_ok(port)


def test_a_body_trickling_in_cannot_extend_the_deadline(server):
    port = server.server_address[1]
    t0 = time.monotonic()
    s = _partial_post(port, declared=1000, sent=b"{")
    s.settimeout(0.2)
    reply = b""
    while time.monotonic() - t0 < BODY_TIMEOUT_S + 5:
        try:
            s.sendall(b" ")  # one byte every 0.2 s: each read gets data, the total never arrives
        except OSError:
            break  # the server closed the connection
        try:
            chunk = s.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        reply += chunk
    elapsed = time.monotonic() - t0
    s.close()
    assert reply.startswith(b"HTTP/1.1 408") and elapsed <= BODY_TIMEOUT_S + 3, (reply[:100], elapsed)


def test_other_clients_are_served_while_a_body_is_stalled(server):
    port = server.server_address[1]
    stalled = _partial_post(port, declared=100, sent=b"{")
    try:
        t0 = time.monotonic()
        assert _state_ok(port) and time.monotonic() - t0 < 2
    finally:
        stalled.close()


# ------------------------------------------------------------------------- the size rule of the other commands


@pytest.fixture(scope="module")
def millimetre_mesh(tmp_path_factory):
    import trimesh

    p = tmp_path_factory.mktemp("mm") / "box_mm.ply"
    trimesh.creation.box(extents=(200.0, 150.0, 100.0)).export(p)  # millimetres
    return p


def _session(scene_service, mesh, tmp_path, **kw) -> Session:
    return Session(
        scene_endpoint=scene_service, mesh_path=str(mesh), out_path=tmp_path / "kp.json", out_arg="kp.json",
        root=tmp_path, units="m", **kw,
    )  # fmt: skip


def test_annotate_refuses_a_millimetre_mesh_read_as_metres(scene_service, millimetre_mesh, tmp_path):
    s = _session(scene_service, millimetre_mesh, tmp_path)
    s.start()
    try:
        assert s.mesh is None
        assert "269.3 m" in s.mesh_error and "1 mm - 20 m" in s.mesh_error and "--force" in s.mesh_error
    finally:
        s.close()


def test_annotate_with_force_loads_the_implausible_size(scene_service, millimetre_mesh, tmp_path):
    s = _session(scene_service, millimetre_mesh, tmp_path, force=True)
    s.start()
    try:
        assert s.mesh is not None and s.mesh_error is None and s.mesh["units"] == "m"
    finally:
        s.close()


def test_keyloc_annotate_takes_force_like_seed_and_generate():
    from clients.cli import build_parser

    ns = build_parser().parse_args(
        ["annotate", "--mesh", "m.ply", "--out", "kp.json", "--units", "m", "--force"]
    )
    assert ns.force is True
    assert build_parser().parse_args(["annotate", "--mesh", "m.ply", "--out", "kp.json"]).force is False


def test_a_client_hanging_up_mid_reply_prints_no_traceback_and_the_server_keeps_serving(server, capsys):
    # what socketserver does when a handler's write hits a closed connection: handle_error inside the except
    for exc in (BrokenPipeError(32, "Broken pipe"), ConnectionResetError(104, "Connection reset by peer")):
        try:
            raise exc
        except ConnectionError:
            server.handle_error(None, ("127.0.0.1", 50000))
    assert capsys.readouterr().err == ""
    assert _state_ok(server.server_address[1])
