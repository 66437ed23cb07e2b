"""CalculiX results: a strict reader of the ASCII .frd of a *FREQUENCY step, and running `ccx` on a deck.

The .frd layout is the one CalculiX GraphiX documents ("Result Format": nodal point coordinate block
2C, element definition block 3C, nodal results blocks 100C with their -4/-5 headers and -1 records,
end of file 9999), in its short (I5 node numbers) or long (I10) ASCII form; the binary form is refused.
CalculiX normalizes every eigenmode to U^T M U = 1 with its own mass matrix (it prints this on its
standard output) and writes the frequency of each mode (cycles per unit time: Hz for the SI decks of
fem.export) as the VALUE of the mode's result block.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ..errors import ModelError, SimulationError
from ..io import atomic_write

CCX_TIMEOUT = 1800.0  # s; the default deck (4249 nodes, 26 eigenpairs) takes ~11 s on one core
NODES_PER_ELEMENT = {1: 8, 2: 6, 3: 4, 4: 20, 5: 15, 6: 10, 7: 3, 8: 6, 9: 4, 10: 8, 11: 2, 12: 3}  # frd types
_WIDTH = {0: 5, 1: 10}  # width of a node or element number: short and long format
_FIELD = 12  # E12.5


class CalculixError(SimulationError):
    """CalculiX could not produce results: `ccx` missing, failed, or timed out."""


@dataclasses.dataclass(frozen=True)
class FrdModes:
    """The modal results of one .frd: the mesh CalculiX solved (for shells, the expanded bricks) and
    every eigenmode's nodal displacements, in the deck's units (SI for fem.export decks)."""

    path: str
    node_ids: np.ndarray  # (K,) frd node numbers, ascending
    coordinates: np.ndarray  # (K, 3) m
    element_ids: np.ndarray  # (E,) frd element numbers
    element_types: np.ndarray  # (E,) frd element type codes (1: 8-node brick)
    connectivity: tuple  # (E,) arrays of frd node numbers, the element's nodes in frd order
    frequencies_hz: np.ndarray  # (m,) every mode of the step, rigid ones included, ascending
    displacements: np.ndarray  # (m, K, 3) per mode, at node_ids (mass-normalized by CalculiX)


class _Lines:
    """Line cursor that turns every problem into a ModelError naming the file and the line."""

    def __init__(self, path, text):
        self.path, self.lines, self.i = str(path), text.splitlines(), 0

    def next(self, what):
        if self.i >= len(self.lines):
            raise ModelError(self.path, "end of file", f"after line {self.i}",
                             f"the file is truncated: expected {what}")
        self.i += 1
        return self.lines[self.i - 1]

    def fail(self, line, expected):
        raise ModelError(self.path, f"line {self.i}", line.strip()[:60], f"expected {expected}")

    def number(self, line, a, b, kind, what):
        try:
            return kind(line[a:b])
        except ValueError:
            self.fail(line, what)


def _format(cur, line, what):
    fmt = cur.number(line, len(line.rstrip()) - 2, len(line), int, f"{what} with a format flag")
    if fmt not in _WIDTH:
        cur.fail(line, f"{what} in ASCII (format 0 or 1, not binary {fmt}): CalculiX writes ASCII unless "
                        "told otherwise")
    return fmt


def _node_block(cur, header):
    count, fmt = cur.number(header, 24, 36, int, "a node count"), _format(cur, header, "a node block")
    w = _WIDTH[fmt]
    ids, xyz = np.empty(count, np.int64), np.empty((count, 3))
    for k in range(count):
        line = cur.next(f"node record {k + 1} of {count}")
        if line[:3] != " -1":
            cur.fail(line, f"node record {k + 1} of {count} (' -1 node x y z')")
        ids[k] = cur.number(line, 3, 3 + w, int, "a node number")
        for j in range(3):
            a = 3 + w + _FIELD * j
            xyz[k, j] = cur.number(line, a, a + _FIELD, float, "three E12.5 coordinates")
    line = cur.next("the end of the node block (' -3')")
    if line.strip() != "-3":
        cur.fail(line, f"the end of the node block after {count} nodes (' -3')")
    return ids, xyz


def _element_block(cur, header):
    count, fmt = cur.number(header, 24, 36, int, "an element count"), _format(cur, header, "an element block")
    w = _WIDTH[fmt]
    ids, types, conn = np.empty(count, np.int64), np.empty(count, np.int64), []
    for k in range(count):
        line = cur.next(f"element record {k + 1} of {count}")
        if line[:3] != " -1":
            cur.fail(line, f"element record {k + 1} of {count} (' -1 element type group material')")
        ids[k] = cur.number(line, 3, 3 + w, int, "an element number")
        types[k] = cur.number(line, 3 + w, 8 + w, int, "an element type")
        if types[k] not in NODES_PER_ELEMENT:
            cur.fail(line, f"an frd element type {sorted(NODES_PER_ELEMENT)}")
        nodes = []
        while len(nodes) < NODES_PER_ELEMENT[types[k]]:
            line = cur.next(f"the nodes of element {ids[k]}")
            if line[:3] != " -2":
                cur.fail(line, f"the nodes of element {ids[k]} (' -2 n1 n2 ...')")
            body = line[3:].rstrip()
            if len(body) % w:
                cur.fail(line, f"node numbers of width {w}")
            nodes += [cur.number(body, a, a + w, int, "node numbers") for a in range(0, len(body), w)]
        if len(nodes) != NODES_PER_ELEMENT[types[k]]:
            cur.fail(line, f"{NODES_PER_ELEMENT[types[k]]} nodes for element type {types[k]}")
        conn.append(np.array(nodes, np.int64))
    line = cur.next("the end of the element block (' -3')")
    if line.strip() != "-3":
        cur.fail(line, f"the end of the element block after {count} elements (' -3')")
    return ids, types, tuple(conn)


def _result_block(cur, header):
    """(dataset name, analysis, mode number, value, node ids, values (K, ncomp))."""
    value = cur.number(header, 12, 24, float, "the block's value (E12.5)")
    count = cur.number(header, 24, 36, int, "the block's node count")
    step = cur.number(header, 58, 63, int, "the block's step number")
    analysis = header[63:73].strip()
    fmt = _format(cur, header, "a result block")
    w = _WIDTH[fmt]
    line = cur.next("the dataset record (' -4')")
    if line[:3] != " -4":
        cur.fail(line, "the dataset record (' -4  NAME  ncomps  irtype')")
    name, ncomp = line[5:13].strip(), cur.number(line, 13, 18, int, "the number of components")
    given = 0
    for _ in range(ncomp):
        line = cur.next("a component record (' -5')")
        if line[:3] != " -5":
            cur.fail(line, f"{ncomp} component records (' -5')")
        exists = line[33:38].strip()  # IEXIST: 1 = computed by the viewer, not in the records
        given += exists != "1"
    ids, vals = np.empty(count, np.int64), np.empty((count, given))
    for k in range(count):
        line = cur.next(f"result record {k + 1} of {count} of {name}")
        if line[:3] != " -1":
            cur.fail(line, f"result record {k + 1} of {count} of {name} (' -1 node values')")
        ids[k] = cur.number(line, 3, 3 + w, int, "a node number")
        row, a = [], 3 + w
        while len(row) < given:
            if a + _FIELD > len(line.rstrip()):  # values continue on ' -2' lines, six per line
                line = cur.next(f"the values of node {ids[k]}")
                if line[:3] != " -2":
                    cur.fail(line, f"{given} values for node {ids[k]}")
                a = 3 + w
            row.append(cur.number(line, a, a + _FIELD, float, "E12.5 values"))
            a += _FIELD
        vals[k] = row
    line = cur.next(f"the end of the {name} block (' -3')")
    if line.strip() != "-3":
        cur.fail(line, f"the end of the {name} block after {count} nodes (' -3')")
    return name, analysis, step, value, ids, vals


def read_frd(path) -> FrdModes:
    """The modal displacements of a CalculiX .frd (ASCII): ModelError naming the file and the line on
    anything malformed or truncated, and when the file holds no modal displacements (the deck needs
    `*NODE FILE` with `U` in its *FREQUENCY step) or a mode's nodes differ from the mesh's."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(path, "file", str(path), f"a readable ASCII CalculiX .frd ({type(exc).__name__}: {exc})"
                         ) from None
    cur = _Lines(path, text)
    nodes = elements = None
    modes = []  # (step, value, ids, values)
    while True:
        line = cur.next("the end-of-file record ' 9999'")
        key = line[:6].strip()
        if key == "9999":
            break
        if key == "2C":
            nodes = _node_block(cur, line)
        elif key == "3C":
            elements = _element_block(cur, line)
        elif key == "100C":
            name, analysis, step, value, ids, vals = _result_block(cur, line)
            if name == "DISP":
                if analysis != "MODAL":
                    cur.fail(line, f"the results of a *FREQUENCY step (analysis MODAL, not {analysis!r})")
                modes.append((step, value, ids, vals))
        elif key not in ("1C", "1U", "1P"):
            cur.fail(line, "a block key (1C, 1U, 1P, 2C, 3C, 100C or 9999)")
    if nodes is None or elements is None:
        raise ModelError(path, "node and element blocks", None, "a .frd holds the mesh (blocks 2C and 3C)")
    if not modes:
        raise ModelError(path, "DISP", None, "no modal displacements: the deck's *FREQUENCY step needs "
                         "'*NODE FILE' with 'U' (stage-sim modes --export writes it)")
    order = np.argsort(nodes[0])
    node_ids, xyz = nodes[0][order], nodes[1][order]
    steps = [m[0] for m in modes]
    if steps != list(range(1, len(modes) + 1)):
        raise ModelError(path, "mode numbers", steps, "one DISP block per mode, modes 1, 2, ... in order")
    freqs = np.array([m[1] for m in modes])
    if np.any(np.diff(freqs) < 0):
        raise ModelError(path, "frequencies", freqs.tolist(), "ascending, as CalculiX writes them")
    disp = np.empty((len(modes), len(node_ids), 3))
    for k, (step, _, ids, vals) in enumerate(modes):
        o = np.argsort(ids)
        if vals.shape[1] != 3 or not np.array_equal(ids[o], node_ids):
            raise ModelError(path, f"mode {step} DISP", f"{len(ids)} nodes x {vals.shape[1]} values",
                             f"three displacements at each of the {len(node_ids)} nodes of the mesh")
        disp[k] = vals[o]
    if not (np.all(np.isfinite(disp)) and np.all(np.isfinite(freqs))):
        raise ModelError(path, "DISP", "non-finite values", "finite displacements and frequencies")
    return FrdModes(str(path), node_ids, xyz, elements[0], elements[1], elements[2], freqs, disp)


def run_ccx(deck, timeout: float = CCX_TIMEOUT, keep_frd=None) -> FrdModes:
    """Run CalculiX (`ccx`, one thread) on the deck in a temporary directory and read its .frd.

    `keep_frd`: a path to keep the .frd at (written atomically). CalculixError when ccx is not on the
    PATH, exits with an error, reports *ERROR, or runs longer than `timeout` seconds.
    """
    exe = shutil.which("ccx")
    if exe is None:
        raise CalculixError("CalculiX (`ccx`) is not on the PATH: install it (Debian/Ubuntu package "
                            "calculix-ccx, `make system-deps`)")
    deck = Path(deck)
    with tempfile.TemporaryDirectory(prefix="stage-sim-ccx-") as tmp:
        shutil.copyfile(deck, Path(tmp) / "job.inp")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "CCX_NPROC_STIFFNESS": "1", "CCX_NPROC_EQUATION_SOLVER": "1"}
        try:
            run = subprocess.run([exe, "-i", "job"], cwd=tmp, capture_output=True, text=True, timeout=timeout,
                                 env=env)
        except subprocess.TimeoutExpired:
            raise CalculixError(f"CalculiX on {deck} did not finish within {timeout:g} s") from None
        errors = [ln.strip() for ln in run.stdout.splitlines() if "*ERROR" in ln]
        frd = Path(tmp) / "job.frd"
        if run.returncode != 0 or errors or not frd.exists():
            detail = "; ".join(errors[:3]) or run.stdout.strip()[-300:] or run.stderr.strip()[-300:]
            raise CalculixError(f"CalculiX failed on {deck} (exit status {run.returncode}): {detail}")
        if keep_frd is None:
            return dataclasses.replace(read_frd(frd), path=f"{deck} (CalculiX results)")
        atomic_write(keep_frd, lambda t: shutil.copyfile(frd, t))
    return read_frd(keep_frd)
