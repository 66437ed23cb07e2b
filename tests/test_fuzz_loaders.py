"""Property-style fuzzing of every model-file loader with a seeded generator: valid files mutated in
type, value (NaN, inf, sign, huge), structure (missing and extra keys, wrong tables) and bytes (garbage,
truncation) must load or end in a ModelError that names the file and a key; never another exception."""
import os
import random
import re
import tomllib

import pytest

from stage_sim.config import load_design, load_hardware, load_materials, load_scenario
from stage_sim.errors import ModelError

from conftest import MODELS, ROOT

FILES = {"design": (load_design, MODELS / "stage_proposed.toml"),
         "hardware": (load_hardware, MODELS / "hardware.toml"),
         "materials": (load_materials, MODELS / "materials.toml"),
         "scenario": (load_scenario, ROOT / "scenarios" / "scan_move.toml"),
         "steps": (load_scenario, ROOT / "scenarios" / "step_move.toml")}
VALUES = ["nan", "inf", "-inf", "-1.0", "0", "1e300", "-1e300", "true", '"text"', "[]", "[1.0, 2.0]", "{}",
          '"../../escape"', "3", "-7", '""']
N_CASES = 120  # per file: mutation kinds x seeds (the loaders are fast: ~1 ms per file)


def _lines(text):
    return [i for i, line in enumerate(text.splitlines()) if re.match(r"^[A-Za-z_]+ = ", line)]


def mutate(text, rng):
    """One seeded mutation of a TOML text (returns text or bytes)."""
    lines = text.splitlines()
    kind = rng.choice(["value", "value", "value", "drop", "extra", "table", "garbage", "truncate", "rename"])
    keyed = _lines(text)
    if kind == "value":
        i = rng.choice(keyed)
        key = lines[i].split(" = ")[0]
        lines[i] = f"{key} = {rng.choice(VALUES)}"
    elif kind == "drop":
        del lines[rng.choice(keyed)]
    elif kind == "extra":
        lines.insert(rng.choice(keyed) + 1, f"unexpected_{rng.randrange(99)} = 1.0")
    elif kind == "table":
        heads = [i for i, line in enumerate(lines) if line.startswith("[")] or [0]
        lines[rng.choice(heads)] = rng.choice(["[surprise]", "[[geometry]]", "[sensors]", "[[control]]"])
    elif kind == "rename":
        i = rng.choice(keyed)
        lines[i] = "x" + lines[i]
    elif kind == "garbage":
        data = bytearray(text.encode())
        for _ in range(rng.randrange(1, 8)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        return bytes(data)
    else:  # truncate
        return text.encode()[:rng.randrange(len(text))]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("which", sorted(FILES))
def test_mutated_files_load_or_name_file_and_key(tmp_path, which):
    loader, source = FILES[which]
    text = source.read_text()
    (tmp_path / "materials.toml").write_text((MODELS / "materials.toml").read_text())
    rng = random.Random(f"fuzz-{which}-{os.environ.get('FUZZ_SEED', '0')}")
    outcomes = {"loaded": 0, "refused": 0}
    for case in range(N_CASES):
        mutated = mutate(text, rng)
        path = tmp_path / ("materials.toml" if which == "materials" else "case.toml")
        (path.write_bytes if isinstance(mutated, bytes) else path.write_text)(mutated)
        try:
            loader(path)
            outcomes["loaded"] += 1
        except ModelError as exc:
            msg = str(exc)
            assert str(path) in msg and exc.key, (case, msg)
            assert "Traceback" not in msg
            outcomes["refused"] += 1
        finally:
            if which == "materials":
                path.write_text((MODELS / "materials.toml").read_text())
    assert outcomes["refused"] > N_CASES // 3, outcomes  # the mutations are not vacuous


def test_unreadable_and_binary_files(tmp_path):

    p = tmp_path / "design.toml"
    p.write_bytes(b"\xff\xfe\x00garbage\x00")
    with pytest.raises(ModelError, match="design.toml.*<file>"):
        load_design(p)
    p.write_text((MODELS / "stage_proposed.toml").read_text())
    if os.geteuid() != 0:  # root reads anything
        p.chmod(0)
        with pytest.raises(ModelError, match="cannot be read"):
            load_design(p)
    with pytest.raises(ModelError, match="not a regular file"):
        load_design(tmp_path)


def test_every_shipped_file_parses():
    for _, path in FILES.values():
        tomllib.loads(path.read_text())
