"""Who may use the control socket, and where it may be bound (no asyncio, no protocol).

Owns: the peer's credentials (``SO_PEERCRED``, supplementary groups from ``/proc``), the
access rule :func:`authorize` (mirrors the socket file's mode and group; root always), the
group lookup :func:`resolve_group`, and the socket path's safety (:func:`prepare_socket_dir`:
a parent directory that is ours or root's and not writable by others; :func:`check_socket_path`:
only a stale socket is replaced, never a file or a live daemon's socket).  Imports only the
standard library and ``daemon.errors``.  Not real-time code.
"""

from __future__ import annotations

import errno
import grp
import os
import socket
import stat
import struct

from daemon.errors import ConfigError, ControlError

SUN_PATH_MAX = 107          # Linux sockaddr_un.sun_path is 108 bytes including the NUL


# ------------------------------------------------------------------------------------------
# access control

def peer_credentials(sock: socket.socket) -> dict:
    """``{"uid", "gid", "pid"}`` of the process at the other end (``SO_PEERCRED``)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return {"uid": uid, "gid": gid, "pid": pid}


def peer_groups(pid: int) -> set[int]:
    """Supplementary group ids of a process (from ``/proc/PID/status``); empty if unknown."""
    try:
        with open(f"/proc/{int(pid)}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Groups:"):
                    return {int(g) for g in line.split()[1:] if g.isdigit()}
    except (OSError, ValueError):
        pass
    return set()


def authorize(peer: dict, *, owner_uid: int, group_gid: int, mode: int,
              groups: set[int] | None = None) -> str | None:
    """Decide whether a peer may use the socket, mirroring its file mode and group.

    Root always may; the daemon's own user may if the mode grants the owner write; a member of
    ``group_gid`` (primary or supplementary, ``groups``) if it grants the group write; anyone if
    it grants others write.  Returns ``None`` when allowed, else the reason for the refusal.
    """
    uid, gid = peer.get("uid"), peer.get("gid")
    if uid == 0:
        return None
    if uid == owner_uid and mode & stat.S_IWUSR:
        return None
    in_group = gid == group_gid or group_gid in (groups or set())
    if in_group and mode & stat.S_IWGRP:
        return None
    if mode & stat.S_IWOTH:
        return None
    return (f"peer uid {uid} gid {gid} (pid {peer.get('pid')}) is not allowed: the socket admits "
            f"root, the daemon's user (uid {owner_uid}) and members of group {group_gid} "
            f"(mode {mode:04o})")


def resolve_group(group: int | str | None) -> int:
    """A group name or gid as a gid (``None`` = the daemon's effective gid)."""
    if group is None:
        return os.getegid()
    if isinstance(group, bool):
        raise ConfigError(f"control socket group must be a group name or gid, got {group!r}")
    if isinstance(group, int):
        if group < 0:
            raise ConfigError(f"control socket group gid must be >= 0, got {group}")
        return group
    if isinstance(group, str) and group.isdigit():
        return int(group)
    try:
        return grp.getgrnam(str(group)).gr_gid
    except KeyError:
        raise ConfigError(f"control socket group {group!r} does not exist on this system") from None


# ------------------------------------------------------------------------------------------
# socket path safety

def _check_dir(path: str) -> None:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise ControlError(f"socket directory {path} is a symbolic link; refusing to use it")
    if not stat.S_ISDIR(st.st_mode):
        raise ControlError(f"socket directory {path} exists and is not a directory")
    if st.st_uid not in (0, os.geteuid()):
        raise ControlError(f"socket directory {path} is owned by uid {st.st_uid}, not by this "
                           f"daemon (uid {os.geteuid()}) or root; refusing to use it")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise ControlError(f"socket directory {path} is writable by others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}) without the sticky bit; someone else "
                           "could replace the socket")


def prepare_socket_dir(path: str, mode: int, gid: int | None) -> None:
    """Make sure the socket's parent directory exists and is safe.

    A directory created here gets permissions derived from the socket's ``mode`` (the group or
    others get search permission only if the socket admits them) and the socket's group; an
    existing one must be a real directory owned by this user or root and not writable by others.
    """
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        grand = os.path.dirname(parent)
        if not os.path.isdir(grand):
            os.makedirs(grand, mode=0o755, exist_ok=True)
        dmode = 0o700 | (0o050 if mode & 0o060 else 0) | (0o005 if mode & 0o006 else 0)
        try:
            os.mkdir(parent, dmode)
        except FileExistsError:
            pass
        else:
            os.chmod(parent, dmode)          # mkdir's mode is filtered by the umask
            if gid is not None and gid != os.getegid():
                try:
                    os.chown(parent, -1, gid)
                except PermissionError as exc:
                    raise ControlError(f"cannot give socket directory {parent} group {gid}: "
                                       f"{exc.strerror}") from None
    _check_dir(parent)


def check_socket_path(path: str) -> None:
    """Refuse a path that would replace anything but a stale socket; remove a stale socket.

    A live socket (a daemon answers on it) is refused too: two daemons must not share one.
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        kind = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else
                "a directory" if stat.S_ISDIR(st.st_mode) else "a regular file"
                if stat.S_ISREG(st.st_mode) else "not a socket")
        raise ControlError(f"control socket path {path} exists and is {kind}; refusing to "
                           "replace it (choose another path or remove it)")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        return                                  # stale: nobody listens; bind replaces it
    except OSError as exc:
        if exc.errno not in (errno.ECONNREFUSED, errno.ENOENT):
            raise ControlError(f"control socket {path} exists and cannot be probed: "
                               f"{exc.strerror}") from None
        return
    finally:
        probe.close()
    raise ControlError(f"control socket {path} is in use by another running process "
                       "(another ambd?); refusing to take it over")
