"""A CAN bus between processes over Unix-domain datagram sockets (no relay process).

Why this exists: SocketCAN/vcan is not available everywhere (containers, CI kernels without
AF_CAN), and python-can's ``virtual`` bus only works inside one process. ``unixcan`` gives a
lossless, per-sender ordered broadcast bus between OS processes that only needs a directory.

Layout: a channel name such as ``"hil0"`` maps to the directory ``<base>/hil0/``; every bus
instance binds one ``SOCK_DGRAM`` socket file ``<pid>-<n>.sock`` in it. A sent frame is written to
every other member. For each member the sender keeps an unbound socket ``connect()``-ed to the
member's file: that avoids a path lookup per frame, and ``poll(POLLOUT)`` on a connected datagram
socket tells exactly when the member's receive queue has room again, so a blocking or timed send
waits without spinning. A full member queue blocks the sender (backpressure), which is what makes
the bus lossless. While blocked, the sender keeps draining its own receive queue into a local
deque, so two members that flood each other cannot deadlock. A non-blocking send
(``timeout=0``, a realtime sender) never waits: what a member cannot take now is queued for that
member alone (``MEMBER_QUEUE_FRAMES`` deep; a full queue drops its oldest frame, counted in
``overruns``), so a slow member loses only its own frames, as a reader behind an overrun CAN
FIFO does. ``send_burst`` puts up to ``MAX_BURST_FRAMES`` frames in one datagram (one system
call and one wake-up per member); ``recv`` hands them out one by one.

Caveat: Linux limits the receive queue of a datagram socket to ``net.unix.max_dgram_qlen``
datagrams (default 10), independent of ``SO_RCVBUF``. A member that never reads therefore stalls
every sender after about ten frames; any python-can reader (``recv`` loop, ``Notifier``,
``can.logger``) keeps up easily.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import itertools
import logging
import os
import select
import socket
import stat
import struct
import threading
import time
import weakref
from typing import Any

import can
from can.bus import LOG as BUS_LOG
from can.typechecking import AutoDetectedConfig, CanFilters

LOG = logging.getLogger(__name__)

#: Environment variable naming the base directory that holds one sub-directory per channel.
ENV_DIR = "HIL_CAN_DIR"
DEFAULT_CHANNEL = "hil0"
_STAT_EVERY_NS = 2_000_000  # 2 ms
SOCK_SUFFIX = ".sock"

#: Wire format: magic, flags, dlc, data length, arbitration id, 64 data bytes (72 bytes).
_MAGIC = 0xC5
_WIRE = struct.Struct("<BBBBI64s")
_WIRE_SIZE = _WIRE.size
_pack = _WIRE.pack
_HEAD = struct.Struct("<BBBBI")  # the record without its data bytes
_HEAD_SIZE = _HEAD.size
_DATA_BYTES = _WIRE_SIZE - _HEAD_SIZE
_unpack_head_from = _HEAD.unpack_from

_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = 1, 2, 4, 8, 16, 32
_F_ALL = 63
#: flags -> (extended, remote, error, fd, bitrate switch, error state indicator)
_FLAG_BITS = tuple(tuple(bool(f & bit) for bit in (_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI))
                   for f in range(_F_ALL + 1))
#: :meth:`UnixCanBus.send_burst` puts up to this many frames in one datagram (records back to
#: back, in order): one system call and one wake-up of each member instead of one per frame.
MAX_BURST_FRAMES = 16

#: Moderate buffers: enough for bursts towards many members, far below the 4 MiB default maximum.
_BUF_BYTES = 1 << 20
#: The directory listing is trusted only once its mtime is this old (coarse fs timestamps).
_SETTLE_NS = 100_000_000
#: sun_path is 108 bytes including the terminating NUL.
_MAX_SUN_PATH = 107

#: A non-blocking send (``timeout=0``) queues what a member cannot take now, per member, this
#: many frames deep (the kernel queue of a datagram socket holds only ~11): the depth of a
#: SocketCAN socket's receive queue in frames, about. A full queue drops its oldest frame, for
#: that member alone (its overrun), as a CAN controller's full FIFO does.
MEMBER_QUEUE_FRAMES = 256

_counter = itertools.count()
_MSG_DONTWAIT = socket.MSG_DONTWAIT
_POLLIN = select.POLLIN
_POLLOUT = select.POLLOUT


def base_dir() -> str:
    """Directory holding one sub-directory per channel: ``$HIL_CAN_DIR`` or a per-user runtime
    directory, so two users (or two test runs with their own ``HIL_CAN_DIR``) never share a bus."""
    env = os.environ.get(ENV_DIR)
    if env:
        return os.path.abspath(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    return os.path.join(runtime, f"hilcan-{os.getuid()}")


def channel_dir(channel: str) -> str:
    """Map a channel name (or an absolute directory path) to the bus directory."""
    if os.path.isabs(channel):
        return os.path.normpath(channel)
    if not channel or "/" in channel or channel in (".", ".."):
        raise can.CanInitializationError(
            f"unixcan: invalid channel {channel!r}: "
            "use a plain name like 'hil0' or an absolute path"
        )
    return os.path.join(base_dir(), channel)


def _mkdirs(path: str) -> os.stat_result:
    """mkdir -p with mode 0o700; raises OSError (ENOTDIR if a component is a plain file)."""
    parent = os.path.dirname(path)
    if parent and parent != path and not os.path.isdir(parent):
        _mkdirs(parent)
    with contextlib.suppress(FileExistsError):
        os.mkdir(path, 0o700)
    st = os.stat(path)
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(errno.ENOTDIR, f"{path} is not a directory")
    return st


def _ensure_dir(path: str) -> None:
    """Create the channel directory; refuse one owned by someone else, because another user
    could otherwise inject frames into our bus."""
    try:
        st = _mkdirs(path)
    except OSError as exc:
        raise can.CanInitializationError(
            f"unixcan: cannot create channel directory {path}: {exc.strerror or exc}"
        ) from None
    if st.st_uid != os.getuid() and os.getuid() != 0:
        raise can.CanInitializationError(f"unixcan: {path} is owned by another user")


def _is_stale(path: str) -> bool:
    """True if ``path`` is a socket file nobody listens on any more (its owner died)."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        probe.connect(path)
    except ConnectionRefusedError:
        return True
    except OSError:
        return False
    finally:
        probe.close()
    return False


def _unlink_stale(path: str) -> None:
    """Remove a dead member's socket file (re-checked first so a live one is never removed)."""
    if _is_stale(path):
        with contextlib.suppress(OSError):
            os.unlink(path)
            LOG.debug("unixcan: removed stale member %s", path)


def _cleanup(sock: socket.socket, path: str, dirpath: str, pid: int, peers: dict) -> None:
    """Close and unlink the own socket; used by shutdown(), garbage collection and atexit.

    Only the creating process unlinks: a forked child inheriting the object must not remove the
    parent's socket file."""
    for peer in list(peers.values()):
        peer.close()
    peers.clear()
    sock.close()
    if os.getpid() != pid:
        return
    with contextlib.suppress(OSError):
        os.unlink(path)
    with contextlib.suppress(OSError):
        os.rmdir(dirpath)  # only succeeds when we were the last member


def _encode(msg: can.Message) -> bytes:
    """Pack a message into the fixed wire struct."""
    flags = (
        (_F_EXT if msg.is_extended_id else 0)
        | (_F_RTR if msg.is_remote_frame else 0)
        | (_F_ERR if msg.is_error_frame else 0)
        | (_F_FD if msg.is_fd else 0)
        | (_F_BRS if msg.bitrate_switch else 0)
        | (_F_ESI if msg.error_state_indicator else 0)
    )
    data = bytes(msg.data) if msg.data else b""
    if len(data) > 64:
        raise ValueError(f"unixcan: {len(data)} data bytes, at most 64 fit a CAN FD frame")
    return _pack(_MAGIC, flags, msg.dlc, len(data), msg.arbitration_id, data)


def live_members(channel: str) -> list[str]:
    """Socket files of the members on ``channel`` now (a dead member's stale file removed)."""
    path = channel_dir(channel)
    try:
        names = sorted(n for n in os.listdir(path) if n.endswith(SOCK_SUFFIX))
    except OSError:
        return []
    live = []
    for n in names:
        full = os.path.join(path, n)
        if _is_stale(full):
            _unlink_stale(full)
        else:
            live.append(n)
    return live


def sweep_channel(channel: str) -> None:
    """Remove the socket files of dead members (a member killed with SIGKILL cannot unlink its
    own) and the channel directory if that leaves it empty."""
    live_members(channel)
    with contextlib.suppress(OSError):
        os.rmdir(channel_dir(channel))


# A member ending with frames queued for a slow reader (a logger under load) hands them over for
# at most this long before it closes: a realtime run's last ticks reach a logger that joined it.
SHUTDOWN_FLUSH_S = 1.0
SHUTDOWN_FLUSH_POLL_S = 0.001


class UnixCanBus(can.BusABC):
    """CAN bus over Unix-domain datagram sockets in a shared directory (see module docstring).

    :param channel: bus name (``"hil0"``, directory ``<base>/hil0``) or an absolute directory.
    :param receive_own_messages: also return own sent frames from :meth:`recv` (``is_rx=False``).
    """

    def __init__(
        self,
        channel: Any = DEFAULT_CHANNEL,
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        self.channel = str(channel) if channel is not None else DEFAULT_CHANNEL
        self._dir = channel_dir(self.channel)
        self._receive_own = bool(receive_own_messages)
        self._can_protocol = can.CanProtocol.CAN_FD
        self._sock = self._bind_own_socket()
        self._fd = self._sock.fileno()
        self._peers: dict[str, socket.socket] = {}
        self._dir_mtime = -1
        self._last_stat_ns = 0
        self._dir_settled = False
        self._rxq: collections.deque[can.Message] = collections.deque()
        self._rx_lock = threading.Lock()
        self._tx_lock = threading.Lock()
        # A send that timed out part-way: its datagram and the members that took it, so that
        # the sender's retry of the same frame skips them (see send()).
        self._partial: tuple[bytes, set[str]] | None = None
        # Non-blocking sends: what each member could not take yet, and since when it has
        # taken nothing (monotonic s); frames dropped from full queues, per member.
        self._pending: dict[str, collections.deque[bytes]] = {}
        self._pending_since: dict[str, float] = {}
        self.overruns: collections.Counter[str] = collections.Counter()
        self.pending_max = 0
        self._wake_pending = False
        self._rxbuf = bytearray(_WIRE_SIZE * MAX_BURST_FRAMES + 1)
        self._fileno_used = False  # someone waits on fileno() (asyncio): keep it readable
        self._poller = select.poll()
        self._poller.register(self._fd, _POLLIN)
        self._finalizer = weakref.finalize(
            self, _cleanup, self._sock, self._path, self._dir, os.getpid(), self._peers
        )
        self.channel_info = f"unixcan channel {self.channel!r} in {self._dir}"
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ----------------------------------------------------------------------------- setup

    def _bind_own_socket(self) -> socket.socket:
        """Bind a uniquely named socket file; retries cover a directory removed concurrently by
        the last member leaving, and a stale file left by a dead process with a recycled pid."""
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _BUF_BYTES)
        for _ in range(20):
            _ensure_dir(self._dir)
            name = f"{os.getpid()}-{next(_counter)}{SOCK_SUFFIX}"
            path = os.path.join(self._dir, name)
            if len(os.fsencode(path)) > _MAX_SUN_PATH:
                sock.close()
                raise can.CanInitializationError(
                    f"unixcan: socket path {path} is longer than {_MAX_SUN_PATH} bytes; "
                    f"use a shorter ${ENV_DIR}"
                )
            try:
                sock.bind(path)
            except FileNotFoundError:
                continue
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    _unlink_stale(path)
                    continue
                sock.close()
                raise can.CanInitializationError(
                    f"unixcan: cannot bind {path}: {exc.strerror or exc}"
                ) from None
            self._path, self._name = path, name
            return sock
        sock.close()
        raise can.CanInitializationError(f"unixcan: could not bind a socket in {self._dir}")

    # ----------------------------------------------------------------------------- members

    def _refresh_members(self) -> None:
        """Re-read the member list, but only when the directory changed (one stat per send).

        Directory mtimes are coarse (one clock tick), so a listing taken within ``_SETTLE_NS`` of
        the last change could miss a same-tick change; such listings are repeated until settled.
        The stat itself is skipped for ``_STAT_EVERY_NS`` after a settled check: at 1 kHz with
        several frames per tick it was a measurable share of the lockstep loop, and a member
        that joins is still seen within that time (one that leaves is caught by ECONNREFUSED)."""
        now = time.monotonic_ns()
        if self._dir_settled and now - self._last_stat_ns < _STAT_EVERY_NS:
            return
        self._last_stat_ns = now
        try:
            mtime = os.stat(self._dir).st_mtime_ns
        except FileNotFoundError:
            mtime = -2
        if mtime == self._dir_mtime and self._dir_settled:
            return
        try:
            names = {
                n for n in os.listdir(self._dir) if n.endswith(SOCK_SUFFIX) and n != self._name
            }
        except FileNotFoundError:
            names = set()
        self._dir_settled = time.time_ns() - mtime > _SETTLE_NS
        self._dir_mtime = mtime
        for name in [n for n in self._peers if n not in names]:
            self._peers.pop(name).close()
        for name in names.difference(self._peers):
            self._connect_member(name)

    def _connect_member(self, name: str) -> None:
        """Open a connected sending socket to one member; dead members are unlinked."""
        path = os.path.join(self._dir, name)
        peer = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            peer.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _BUF_BYTES)
            peer.connect(path)
        except ConnectionRefusedError:
            peer.close()
            _unlink_stale(path)
            return
        except OSError as exc:
            peer.close()
            if exc.errno not in (errno.ENOENT, errno.ENOTDIR):
                LOG.warning("unixcan: cannot reach member %s: %s", path, exc)
            return
        self._peers[name] = peer

    def _drop_member(self, name: str) -> None:
        """Forget a member whose socket went away; unlink its file if its owner died."""
        peer = self._peers.pop(name, None)
        if peer is not None:
            peer.close()
        _unlink_stale(os.path.join(self._dir, name))

    # ----------------------------------------------------------------------------- send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other member; block while a member's queue is full.

        A frame on a CAN bus reaches each receiver once. If a send times out part-way (one
        member's queue full), the members before it already have the frame; when the sender
        retries that same frame (the next send carries the same bytes) they are skipped, so
        they never see it twice (a repeated E2E counter, a duplicate in a log). Any other frame
        ends the retry: the members that missed the frame have lost it, as an overrun would.

        :raises can.CanOperationError: if ``timeout`` expires before every member took the frame.
        """
        if self._is_shutdown:
            raise can.CanOperationError("unixcan: bus is shut down")
        self._send_datagram(_encode(msg), (msg,), timeout)

    def send_burst(self, msgs: list[can.Message], timeout: float | None = None) -> None:
        """Send ``msgs`` in order, as :meth:`send` would one by one, in as few datagrams as
        ``MAX_BURST_FRAMES`` allows: every member receives them together and in order (a
        sender's frames of one tick), with one system call per member instead of one per frame.
        Readers see single frames (``recv`` splits a burst)."""
        if self._is_shutdown:
            raise can.CanOperationError("unixcan: bus is shut down")
        for i in range(0, len(msgs), MAX_BURST_FRAMES):
            part = msgs[i:i + MAX_BURST_FRAMES]
            self._send_datagram(b"".join(_encode(m) for m in part), part, timeout)

    def _send_datagram(self, data: bytes, msgs: tuple[can.Message, ...] | list[can.Message],
                       timeout: float | None) -> None:
        with self._tx_lock:
            self._refresh_members()
            if timeout == 0:
                self._send_queued(data)
                if self._receive_own:
                    for msg in msgs:
                        self._echo(msg)
                return
            deadline = None if timeout is None else time.monotonic() + timeout
            partial, self._partial = self._partial, None
            done = partial[1] if partial is not None and partial[0] == data else set()
            for name, peer in list(self._peers.items()):
                if name in done:
                    continue
                try:
                    peer.send(data, _MSG_DONTWAIT)
                except BlockingIOError:
                    try:
                        self._send_blocking(name, peer, data, deadline)
                    except can.CanOperationError:
                        self._partial = (data, done)
                        raise
                except OSError:  # ECONNREFUSED: member died or left
                    self._drop_member(name)
                done.add(name)
            if self._receive_own:  # under the tx lock: echoes keep send order across threads
                for msg in msgs:
                    self._echo(msg)

    # --------------------------------------------------------- non-blocking sends (queued)
    def _send_queued(self, data: bytes) -> None:
        """``send(msg, timeout=0)``: hand the frame to every member that has room now; queue it
        for the others (behind what already waits for them), never wait. A realtime sender
        then never waits for a slow member, and a slow member loses only its own frames."""
        for name, peer in list(self._peers.items()):
            q = self._pending.get(name)
            if q is None:
                try:
                    peer.send(data, _MSG_DONTWAIT)
                    continue
                except BlockingIOError:
                    q = self._pending[name] = collections.deque()
                    self._pending_since[name] = time.monotonic()
                except OSError:
                    self._forget(name)
                    continue
            if len(q) >= MEMBER_QUEUE_FRAMES:
                q.popleft()
                self.overruns[name] += 1
            q.append(data)
            self.pending_max = max(self.pending_max, len(q))
            self._flush_member(name, peer, q)

    def _flush_member(self, name: str, peer: socket.socket, q: collections.deque[bytes]) -> None:
        took = False
        while q:
            try:
                peer.send(q[0], _MSG_DONTWAIT)
            except BlockingIOError:
                break
            except OSError:
                self._forget(name)
                return
            q.popleft()
            took = True
        if not q:
            del self._pending[name]
            del self._pending_since[name]
        elif took:
            self._pending_since[name] = time.monotonic()

    def _forget(self, name: str) -> None:
        self._pending.pop(name, None)
        self._pending_since.pop(name, None)
        self._drop_member(name)

    def flush_tx(self) -> bool:
        """Hand queued frames (of non-blocking sends) to the members that have room now; True
        while some still wait. Never waits."""
        with self._tx_lock:
            for name in list(self._pending):
                peer = self._peers.get(name)
                if peer is None:
                    self._pending.pop(name)
                    self._pending_since.pop(name)
                else:
                    self._flush_member(name, peer, self._pending[name])
            return bool(self._pending)

    def stalled_member(self, older_than_s: float) -> str | None:
        """A member with queued frames that has taken none for ``older_than_s``, if any."""
        now = time.monotonic()
        for name, since in self._pending_since.items():
            if now - since > older_than_s:
                return name
        return None

    def _send_blocking(
        self, name: str, peer: socket.socket, data: bytes, deadline: float | None
    ) -> None:
        """Wait until the member has queue space, draining our own queue meanwhile so that two
        members flooding each other cannot deadlock."""
        poller = select.poll()  # a poll object must not be shared with a recv() in another thread
        poller.register(peer.fileno(), _POLLOUT)
        poller.register(self._fd, _POLLIN)
        while True:
            if deadline is None:
                wait_ms = None
            else:
                wait_ms = max(0, int((deadline - time.monotonic()) * 1000 + 0.999))
            events = poller.poll(wait_ms)
            if any(fd == self._fd for fd, _ in events):
                self._drain()
            try:
                peer.send(data, _MSG_DONTWAIT)
                return
            except BlockingIOError:
                pass
            except OSError:
                self._drop_member(name)
                return
            if deadline is not None and time.monotonic() >= deadline:
                raise can.CanOperationError(
                    f"unixcan: send timed out: member {name} on {self.channel!r} is not reading"
                )

    def _echo(self, msg: can.Message) -> None:
        """Queue a copy of a sent frame for our own recv(), after everything received so far."""
        echo = can.Message(
            timestamp=time.time(),
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            channel=self.channel,
            dlc=msg.dlc,
            data=msg.data,
            is_fd=msg.is_fd,
            is_rx=False,
            bitrate_switch=msg.bitrate_switch,
            error_state_indicator=msg.error_state_indicator,
            check=False,
        )
        with self._rx_lock:
            self._drain_locked()
            self._rxq.append(echo)
            self._wake_locked()

    # ----------------------------------------------------------------------------- receive

    def _drain(self) -> None:
        with self._rx_lock:
            self._drain_locked()
            if self._rxq:
                self._wake_locked()

    def _drain_locked(self) -> None:
        """Move every datagram already queued in the kernel into the local deque (order kept)."""
        while True:
            try:
                n = self._sock.recv_into(self._rxbuf, 0, _MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if n == 0:
                self._wake_pending = False
                continue
            self._decode_into(n, self._rxq)

    def _wake_locked(self) -> None:
        """Keep fileno() readable while the deque holds frames (asyncio Notifier relies on it):
        one empty datagram to ourselves, discarded by recv()."""
        if self._wake_pending:
            return
        with contextlib.suppress(OSError):  # queue full means readable anyway
            self._sock.sendto(b"", _MSG_DONTWAIT, self._path)
            self._wake_pending = True

    def _decode_into(self, n: int, out: collections.deque[can.Message]) -> None:
        """Append the frames of the datagram in the receive buffer (one, or a burst) to ``out``;
        a foreign datagram (not whole records, a wrong magic) is ignored whole."""
        if n == 0 or n % _WIRE_SIZE or n > _WIRE_SIZE * MAX_BURST_FRAMES:
            return
        buf = self._rxbuf
        if buf[0:n:_WIRE_SIZE].count(_MAGIC) != n // _WIRE_SIZE:  # every record's magic byte
            return
        t = time.time()
        channel = self.channel
        for i in range(0, n, _WIRE_SIZE):
            _magic, flags, dlc, length, arb_id = _unpack_head_from(buf, i)
            ext, rtr, err, fd, brs, esi = _FLAG_BITS[flags & _F_ALL]
            start = i + _HEAD_SIZE
            # can.Message by position (canlayer.message.MESSAGE_PARAMS): the data a bytearray
            # of at most the record's 64 bytes, taken as it is
            out.append(can.Message(t, arb_id, ext, rtr, err, channel, dlc,
                                   buf[start:start + min(length, _DATA_BYTES)], fd, True, brs,
                                   esi, False))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """``BusABC.recv``; a non-blocking one (``timeout=0``, a lockstep poll) without its two
        clock reads: the frame there now or None at once (None also when the frame does not
        pass the filters, as ``BusABC.recv(0)`` gives it)."""
        if timeout is None or timeout > 0:
            return super().recv(timeout)
        msg, already_filtered = self._recv_internal(0)
        if msg is not None and (already_filtered or self._matches_filters(msg)):
            BUS_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
            return msg
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Return the next frame (local deque first, then the socket); BusABC does filtering."""
        if self._is_shutdown:
            raise can.CanOperationError("unixcan: bus is shut down")
        rxq = self._rxq
        if rxq:
            return rxq.popleft(), False
        if timeout is None:
            ready = self._poller.poll()
        else:
            ready = self._poller.poll(max(0, int(timeout * 1000 + 0.999)) if timeout > 0 else 0)
        with self._rx_lock:
            if rxq:  # a concurrent send() drained the socket meanwhile
                return rxq.popleft(), False
            if not ready:
                return None, False
            try:
                n = self._sock.recv_into(self._rxbuf, 0, _MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return None, False
            if n == 0:
                self._wake_pending = False
                return None, False
            self._decode_into(n, rxq)
            if not rxq:
                return None, False
            msg = rxq.popleft()
            if rxq and self._fileno_used:
                self._wake_locked()  # the rest of a burst waits here: fileno() stays readable
            return msg, False

    # ----------------------------------------------------------------------------- misc

    def fileno(self) -> int:
        """The own socket: readable whenever recv(0) would return a frame."""
        self._fileno_used = True
        return self._fd

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: send() returns only once every member has the frame queued."""

    def shutdown(self) -> None:
        """Hand the frames still queued for slow members over (for at most
        ``SHUTDOWN_FLUSH_S``: a member that reads on gets every frame this one sent, also when
        it ends right after its last send), then close and unlink the own socket; remove the
        channel directory if we were last."""
        if self._is_shutdown:
            return
        deadline = time.monotonic() + SHUTDOWN_FLUSH_S
        while self.flush_tx() and time.monotonic() < deadline:
            time.sleep(SHUTDOWN_FLUSH_POLL_S)
        super().shutdown()
        with self._tx_lock:
            self._finalizer()

    @property
    def socket_path(self) -> str:
        """Path of this member's socket file (useful for diagnostics and tests)."""
        return self._path

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """Every existing channel directory under the base directory."""
        base = base_dir()
        try:
            names = sorted(os.listdir(base))
        except OSError:
            return []
        return [
            {"interface": "unixcan", "channel": n}
            for n in names
            if os.path.isdir(os.path.join(base, n))
        ]
