"""The world's trajectory streamed to a file as it is recorded, and read back as a
``Trajectory`` (``contract/trajectory.py``) whose arrays are views of that file.

A run's trajectory grows by one row a tick (about 470 B at N = 5 in 2-D, 590 MB an hour at
100 ticks/s): the world process keeps only the rows it has not written yet, one block of at most
``BLOCK_BYTES``, and appends each full block to ``trajectory.npy`` in its result directory. The
file is a NumPy ``.npy`` of one structured row per tick (``row_dtype``): ``np.load`` reads it,
and ``np.load(path, mmap_mode=...)`` maps it without reading it.

Row k holds the state of tick k (t, p, v, p0hat, v0hat, p0, v0), its link states (link_state,
link_up, leader_up, active), and the controls applied over the tick before: ``u_prev`` = u(k-1)
and ``u0_prev`` = u0(k-1) (zeros in row 0). So a row is complete once tick k has been integrated,
the world's ``world/state`` message of tick k is one row, and a run cut at tick k (an abort) is
the file's first k + 1 rows: states 0..k, controls 0..k-1, as ``Trajectory.truncated`` cuts it.

The header is written first with the planned count (ticks + 1) and rewritten by ``close`` with
the rows written, padded to the same length. A world killed before ``close`` leaves a file whose
header promises more rows than it holds: ``read_trajectory`` refuses it, naming the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from formation.contract.errors import UserError
from formation.contract.trajectory import AnyVector, StateRow, Trajectory

STREAM_FILE = "trajectory.npy"  # in the world's result directory
BLOCK_BYTES = 256 * 1024  # the rows held in memory before they are written, at most

_MAGIC = b"\x93NUMPY\x01\x00"  # .npy format 1.0: a 2-byte header length
_ALIGN = 64  # the .npy header pads the data's start to a multiple of 64 (numpy's ARRAY_ALIGN)
_SLACK = 16  # room in the header for a count with more digits (never needed: rows <= ticks + 1)


def row_dtype(n: int, dim: int, n_edges: int) -> np.dtype[np.void]:
    """One tick of the trajectory as a structured row (aligned: each float64 at a multiple of 8)."""
    nm = (n, dim)
    return np.dtype(
        [
            ("t", "<f8"),
            ("p", "<f8", nm),
            ("v", "<f8", nm),
            ("p0hat", "<f8", nm),
            ("v0hat", "<f8", nm),
            ("u_prev", "<f8", nm),
            ("p0", "<f8", (dim,)),
            ("v0", "<f8", (dim,)),
            ("u0_prev", "<f8", (dim,)),
            ("link_state", "i1", (n_edges,)),
            ("link_up", "?", (n_edges,)),
            ("leader_up", "?", (n,)),
            ("active", "?", (n,)),
        ],
        align=True,
    )


def _header(dtype: np.dtype[np.void], rows: int, length: int | None = None) -> bytes:
    """The .npy header of ``rows`` rows of ``dtype``, padded with spaces to ``length`` bytes in
    all (None: the next multiple of 64 after the text and ``_SLACK`` spaces)."""
    descr = np.lib.format.dtype_to_descr(dtype)
    text = f"{{'descr': {descr!r}, 'fortran_order': False, 'shape': ({rows},), }}"
    body = text.encode("latin1")
    fixed = len(_MAGIC) + 2
    if length is None:
        length = -(-(fixed + len(body) + _SLACK + 1) // _ALIGN) * _ALIGN
    pad = length - fixed - len(body) - 1
    if pad < 0 or length - fixed > 0xFFFF:
        raise ValueError(f"a .npy header of {length} bytes cannot hold {rows} rows")
    return _MAGIC + (length - fixed).to_bytes(2, "little") + body + b" " * pad + b"\n"


class TrajectoryStream:
    """Records a run's trajectory as ``world/tick.py`` runs it (the calls of ``Trajectory``'s
    recording methods), keeping one block of rows in memory and appending each full block to
    ``path`` (None: the rows are dropped once the block is full: a world that writes no result).

    Rows are recorded in order: a call for row k + B (B rows a block) writes the block of rows
    k .. k + B - 1 and starts the next one, so a call may reach back only into the current block.
    :meth:`close` writes what is left and the header's final count."""

    def __init__(
        self,
        path: str | Path | None,
        ticks: int,
        n: int,
        dim: int,
        edges: Sequence[tuple[int, int]],
        block_bytes: int = BLOCK_BYTES,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._ticks = ticks
        self.dtype = row_dtype(n, dim, len(edges))
        self.block = np.zeros(max(1, block_bytes // self.dtype.itemsize), dtype=self.dtype)
        self._fields = {name: self.block[name] for name in self.dtype.names or ()}
        self._reset()
        self.base = 0  # the tick of the block's first row
        self.written = 0  # rows in the file
        self.closed = False
        self._fh: IO[bytes] | None = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._header = _header(self.dtype, ticks + 1)
            self._fh = open(self.path, "wb")  # noqa: SIM115  closed by close()
            self._fh.write(self._header)

    @property
    def ticks(self) -> int:
        return self._ticks

    @property
    def rows_in_memory(self) -> int:
        return int(self.block.shape[0])

    def _reset(self) -> None:
        self.block.fill(0)
        self._fields["leader_up"][:] = True  # as Trajectory.empty: a row never recorded
        self._fields["active"][:] = True

    def _at(self, k: int) -> int:
        """Row k's index in the block (the block before it written once k is past it)."""
        i = k - self.base
        if i >= self.rows_in_memory:
            if i != self.rows_in_memory:
                raise ValueError(f"row {k} skips rows (the block starts at row {self.base})")
            self._write(self.rows_in_memory)
            self.base += self.rows_in_memory
            self._reset()
            i = 0
        elif i < 0:
            raise ValueError(f"row {k} is written already (the block starts at row {self.base})")
        return i

    def _write(self, count: int) -> None:
        if self._fh is not None and count > 0:
            self._fh.write(self.block[:count].tobytes())
        self.written += count

    # the calls of world/tick.py (as Trajectory's) -----------------------------------------------

    def record_state(self, k: int, t: float, world: Any, p0: AnyVector, v0: AnyVector) -> None:
        """Row k's state, from a WorldCore and the leader's state (as ``Trajectory``'s)."""
        i, f = self._at(k), self._fields
        f["t"][i] = t
        f["p"][i], f["v"][i] = world.p, world.v
        f["p0hat"][i], f["v0hat"][i] = world.p0hat, world.v0hat
        f["p0"][i], f["v0"][i] = p0, v0

    def record_u0(self, k: int, u0: AnyVector) -> None:
        """u0 applied over tick k (it comes with the leader's state of tick k + 1): row k + 1."""
        self._fields["u0_prev"][self._at(k + 1)] = u0

    def record_links(
        self,
        k: int,
        state: NDArray[np.int8],
        leader_up: NDArray[np.bool_],
        active: NDArray[np.bool_],
    ) -> None:
        i, f = self._at(k), self._fields
        f["link_state"][i] = state
        f["link_up"][i] = state == 0
        f["leader_up"][i] = leader_up
        f["active"][i] = active

    def record_u(self, k: int, u: AnyVector) -> None:
        """u(k), the followers' controls over tick k: row k + 1."""
        self._fields["u_prev"][self._at(k + 1)] = u

    def row(self, k: int) -> StateRow:
        """Row k as recorded (it must be in the current block)."""
        i = k - self.base
        if not 0 <= i < self.rows_in_memory:
            raise ValueError(f"row {k} is not in memory (rows {self.base}..)")
        f = self._fields
        return StateRow(
            float(f["t"][i]),
            f["p"][i],
            f["v"][i],
            f["p0hat"][i],
            f["v0hat"][i],
            f["p0"][i],
            f["v0"][i],
            f["link_state"][i],
            f["leader_up"][i],
            f["active"][i],
            f["u_prev"][i] if k > 0 else None,
            f["u0_prev"][i] if k > 0 else None,
        )

    def close(self, rows: int) -> None:
        """The run's first ``rows`` rows are its trajectory (ticks + 1, or k + 1 for a run cut
        at tick k): write what is left of them and the header's count, and close the file."""
        if self.closed:
            return
        self.closed = True
        if not 0 < rows <= self._ticks + 1:
            raise ValueError(f"{rows} rows: a run of {self._ticks} ticks has 1..{self._ticks + 1}")
        if rows - self.base > self.rows_in_memory:
            raise ValueError(f"row {rows - 1} was never recorded (the block ends before it)")
        self._write(max(rows - self.base, 0))
        if self._fh is None:
            return
        fh = self._fh
        if rows < self.written:  # rows recorded past the cut (never by world/tick.py's order)
            fh.truncate(len(self._header) + rows * self.dtype.itemsize)
            self.written = rows
        fh.seek(0)
        fh.write(_header(self.dtype, rows, len(self._header)))
        fh.close()


def read_trajectory(path: str | Path, edges: Sequence[tuple[int, int]]) -> Trajectory:
    """The trajectory of a file ``TrajectoryStream`` wrote, its arrays views of the file mapped
    copy-on-write (nothing is read until used; the kernel may drop what was read: the memory
    is the page cache's, not the process's own). ``edges``: the scenario's graph (1-based)."""
    try:
        rec = np.load(path, mmap_mode="c")
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read the world's trajectory: {exc}") from None
    names = set(rec.dtype.names or ())
    missing = sorted(set(row_dtype(1, 2, 0).names or ()) - names)
    if rec.ndim != 1 or missing or rec.shape[0] < 1:
        raise UserError(f"{path}: not a trajectory stream (missing {', '.join(missing) or 'rows'})")

    def field(name: str) -> Any:  # a plain ndarray view of one field (not a np.memmap)
        return np.ndarray.view(rec[name], np.ndarray)

    return Trajectory(
        t=field("t"),
        p=field("p"),
        v=field("v"),
        p0hat=field("p0hat"),
        v0hat=field("v0hat"),
        u=field("u_prev")[1:],
        p0=field("p0"),
        v0=field("v0"),
        u0=field("u0_prev")[1:],
        edges=np.array(edges, dtype=np.int64).reshape(-1, 2),
        link_up=field("link_up"),
        link_state=field("link_state"),
        leader_up=field("leader_up"),
        active=field("active"),
    )
