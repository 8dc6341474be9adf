"""Who may use the control socket: peer authorization, the socket's mode and group, path safety
(regular files, symlinks, unsafe parents, stale sockets) and the constructor's arguments.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import time

import pytest

from daemon.control import ControlServer, authorize
from daemon.errors import ControlError

from tests._control_fakes import Conn, FakeAPI, sock_dir


def test_authorize_rules():
    own = dict(owner_uid=1000, group_gid=500)
    assert authorize({"uid": 0, "gid": 0, "pid": 1}, mode=0o600, **own) is None
    assert authorize({"uid": 1000, "gid": 1000, "pid": 1}, mode=0o600, **own) is None
    assert authorize({"uid": 1001, "gid": 500, "pid": 1}, mode=0o660, **own) is None
    assert authorize({"uid": 1001, "gid": 7, "pid": 1}, mode=0o660, groups={500}, **own) is None
    why = authorize({"uid": 1001, "gid": 7, "pid": 42}, mode=0o660, groups={8}, **own)
    assert why and "uid 1001" in why and "group 500" in why and "0660" in why
    assert authorize({"uid": 1001, "gid": 500, "pid": 1}, mode=0o600, **own) is not None
    assert authorize({"uid": 1001, "gid": 7, "pid": 1}, mode=0o666, **own) is None


def test_socket_mode_and_group(sock_dir):
    gid = 12345
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "sub", "c.sock"), mode=0o660, group=gid)
    with srv:
        st_ = os.lstat(srv.path)
        assert stat.S_ISSOCK(st_.st_mode) and stat.S_IMODE(st_.st_mode) == 0o660
        assert st_.st_gid == gid and st_.st_uid == os.geteuid()
        d = os.lstat(os.path.dirname(srv.path))
        assert stat.S_IMODE(d.st_mode) == 0o750 and d.st_gid == gid
        assert not [n for n in os.listdir(os.path.dirname(srv.path)) if n.startswith(".ctl")]
    assert not os.path.exists(srv.path)          # removed on stop


def _child_connect(path, uid, gid, groups=(), send_after_s=0.0):
    """Fork; the child drops to uid/gid and tries the socket (sending its request
    ``send_after_s`` after the connect). Returns what it saw."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:      # child
        try:
            os.close(r)
            os.setgroups(list(groups))
            os.setgid(gid)
            os.setuid(uid)
            try:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(30)
                s.connect(path)
                time.sleep(send_after_s)
                s.sendall(b'{"id":1,"cmd":"version"}\n')
                data = b""
                while b"\n" not in data:
                    chunk = s.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                out = data.split(b"\n")[0] or b'{"eof":true}'
            except PermissionError:
                out = b'{"connect":"EACCES"}'
            except BaseException as exc:      # report, so the parent's assertion says what
                out = json.dumps({"child_error": repr(exc)}).encode()
            os.write(w, out)
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while True:
        chunk = os.read(r, 65536)
        if not chunk:
            break
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return json.loads(data)


NOBODY = 65534


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to setuid a child")
def test_peer_outside_mode_and_group_is_refused(sock_dir):
    os.chmod(sock_dir, 0o755)
    group = 4242
    with ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), mode=0o660, group=group) as srv:
        # the kernel refuses by the file mode ...
        assert _child_connect(srv.path, NOBODY, NOBODY) == {"connect": "EACCES"}
        # ... a member of the socket's group gets in (supplementary group) ...
        r = _child_connect(srv.path, NOBODY, NOBODY, groups=[group])
        assert r["ok"] is True
        # ... and the server checks credentials itself as well: with the file opened to
        # everyone but the server configured 0660, an outsider is refused by SO_PEERCRED
        os.chmod(srv.path, 0o666)
        r = _child_connect(srv.path, NOBODY, NOBODY)
        assert r["ok"] is False and "permission denied" in r["error"] and "uid 65534" in r["error"]
        assert srv.stats["refused"] == 1


def test_a_refused_client_that_sends_late_still_reads_the_reason(sock_dir):
    """The server waits for the refused client's request before it closes: closed at once,
    a request sent 0.3 s after the connect met EPIPE, and the client never learnt why."""
    os.chmod(sock_dir, 0o755)
    with ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), mode=0o660, group=4242) as srv:
        os.chmod(srv.path, 0o666)
        r = _child_connect(srv.path, NOBODY, NOBODY, send_after_s=0.3)
        assert r.get("ok") is False and "permission denied" in r["error"], r
        assert srv.stats["refused"] == 1


def test_refuses_to_replace_a_regular_file(sock_dir):
    path = os.path.join(sock_dir, "c.sock")
    with open(path, "w") as fh:
        fh.write("precious")
    with pytest.raises(ControlError, match="regular file; refusing"):
        ControlServer(FakeAPI(), path).start()
    assert open(path).read() == "precious"


def test_refuses_symlink_and_directory(sock_dir):
    target = os.path.join(sock_dir, "target")
    open(target, "w").close()
    link = os.path.join(sock_dir, "c.sock")
    os.symlink(target, link)
    with pytest.raises(ControlError, match="symbolic link"):
        ControlServer(FakeAPI(), link).start()
    os.unlink(link)
    os.mkdir(link)
    with pytest.raises(ControlError, match="directory"):
        ControlServer(FakeAPI(), link).start()
    os.rmdir(link)


def test_refuses_unsafe_parent_directory(sock_dir):
    bad = os.path.join(sock_dir, "open")
    os.mkdir(bad)
    os.chmod(bad, 0o777)
    with pytest.raises(ControlError, match="writable by others"):
        ControlServer(FakeAPI(), os.path.join(bad, "c.sock")).start()
    real = os.path.join(sock_dir, "real")
    os.mkdir(real)
    os.symlink(real, os.path.join(sock_dir, "lnk"))
    with pytest.raises(ControlError, match="symbolic link"):
        ControlServer(FakeAPI(), os.path.join(sock_dir, "lnk", "c.sock")).start()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to chown")
def test_refuses_a_directory_owned_by_someone_else(sock_dir):
    theirs = os.path.join(sock_dir, "theirs")
    os.mkdir(theirs, 0o755)
    os.chown(theirs, NOBODY, NOBODY)
    with pytest.raises(ControlError, match="owned by uid 65534"):
        ControlServer(FakeAPI(), os.path.join(theirs, "c.sock")).start()
    assert os.listdir(theirs) == []


def test_stale_socket_replaced_live_socket_refused(sock_dir):
    path = os.path.join(sock_dir, "c.sock")
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)
    stale.close()                                # nobody listens: stale
    with ControlServer(FakeAPI(), path) as srv:
        assert Conn(path).ask({"id": 1, "cmd": "version"})["ok"]
        with pytest.raises(ControlError, match="in use by another running process"):
            ControlServer(FakeAPI(), path).start()
        assert Conn(path).ask({"id": 1, "cmd": "version"})["ok"]   # the first one unharmed
    assert not os.path.exists(srv.path)


def test_bad_constructor_arguments():
    from daemon.errors import ConfigError
    with pytest.raises(ConfigError, match="at most 107"):
        ControlServer(FakeAPI(), "/tmp/" + "x" * 200)
    with pytest.raises(ConfigError, match="mode"):
        ControlServer(FakeAPI(), "/tmp/a.sock", mode=0o1777)
    with pytest.raises(ConfigError, match="owner write"):
        ControlServer(FakeAPI(), "/tmp/a.sock", mode=0o060)
    with pytest.raises(ConfigError, match="does not exist"):
        ControlServer(FakeAPI(), "/tmp/a.sock", group="no-such-group-ambd")
    with pytest.raises(ConfigError, match="max_line"):
        ControlServer(FakeAPI(), "/tmp/a.sock", max_line=0)
