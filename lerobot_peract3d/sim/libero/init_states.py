"""LIBERO's fixed initial states, read without running the code a pickle may name.

LIBERO ships them as torch zip archives (`<init_states>/<suite>/<task>.pruned_init`) holding one pickled numpy
array; LIBERO and LeRobot read them with `torch.load(weights_only=False)`, which runs any global the file names.
Here only numpy's array reconstruction (and `_codecs.encode` for latin-1, which pickle protocol 2 uses for the
array's bytes) is resolved; any other global is refused, naming it and the file, before anything is called.

    python -m lerobot_peract3d.sim.libero.init_states      # self-check: a crafted file is refused, the real ones load
"""

from __future__ import annotations

import codecs
import pickle
import zipfile
from pathlib import Path

import numpy as np

from lerobot_peract3d.safe_pickle import RefusedGlobalError, loads_restricted

_reconstruct = np.ndarray((0,)).__reduce__()[0]  # numpy's array reconstructor, under whichever module numpy keeps it


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """`_codecs.encode` as pickle protocol 2 uses it for bytes (latin-1 only: no other codec is reachable)."""
    if encoding != "latin1" or not isinstance(text, str):
        raise pickle.UnpicklingError(f"_codecs.encode is allowed only for latin1 text, got {encoding!r}")
    return codecs.encode(text, "latin1")


# (module, name) -> what it stands for: numpy 1.x pickles name numpy.core, numpy 2.x numpy._core
ALLOWED_GLOBALS: dict[tuple[str, str], object] = {
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("_codecs", "encode"): _latin1_encode,
}


class InitStatesError(ValueError):
    """An init-states file that is not one numpy float array of simulator states."""


def _pickle_bytes(path: Path) -> tuple[bytes, str]:
    """The pickle inside a torch zip archive (its single `*/data.pkl`), or the whole file if it is a plain pickle."""
    if not zipfile.is_zipfile(path):
        return path.read_bytes(), str(path)
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pickles) != 1:
            raise InitStatesError(f"{path}: expected one data.pkl in the archive, found {pickles}")
        tensors = [n for n in archive.namelist() if "/data/" in n]
        if tensors:
            raise InitStatesError(f"{path}: holds torch tensor storages {tensors[:3]}; LIBERO's init states are "
                                  f"plain numpy arrays")
        return archive.read(pickles[0]), f"{path}:{pickles[0]}"


def load_init_states(path: str | Path) -> np.ndarray:
    """(n_states, state_dim) float64: one flattened MuJoCo state (time, qpos, qvel) per row."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"LIBERO init states not found: {path}")
    data, source = _pickle_bytes(path)
    try:
        states = loads_restricted(data, ALLOWED_GLOBALS, source)
    except RefusedGlobalError:
        raise
    except pickle.UnpicklingError as e:
        raise InitStatesError(str(e)) from None
    if not isinstance(states, np.ndarray) or states.ndim != 2 or states.dtype.kind != "f":
        raise InitStatesError(f"{source}: expected a 2-D float array of states, got "
                              f"{type(states).__name__} {getattr(states, 'shape', '')} {getattr(states, 'dtype', '')}")
    if not np.all(np.isfinite(states)):
        raise InitStatesError(f"{source}: holds non-finite values")
    return states.astype(np.float64)


def init_states_path(init_states_root: Path, suite: str, task_name: str) -> Path:
    return Path(init_states_root) / suite / f"{task_name}.pruned_init"


def self_check() -> None:
    """A crafted archive naming os.system is refused before it runs; every shipped libero_goal file loads."""
    import tempfile

    from lerobot_peract3d.sim.libero.install import ensure_libero

    marker = Path(tempfile.gettempdir()) / "peract3d_init_states_self_check_ran"
    marker.unlink(missing_ok=True)
    evil = f"cos\nsystem\n(S'touch {marker}'\ntR.".encode()  # protocol 0: os.system("touch ...")
    with tempfile.TemporaryDirectory() as tmp:
        crafted = Path(tmp) / "crafted.pruned_init"
        with zipfile.ZipFile(crafted, "w") as archive:
            archive.writestr("archive/data.pkl", evil)
            archive.writestr("archive/version", "3\n")
        try:
            load_init_states(crafted)
        except RefusedGlobalError as e:
            assert "os.system" in str(e) and str(crafted) in str(e), e
            print(f"[init_states] refused as it should: {e}")
        else:
            raise AssertionError("a file naming os.system was loaded")
    assert not marker.exists(), "the crafted file's command ran"
    paths = ensure_libero()
    files = sorted((paths.init_states / "libero_goal").glob("*.pruned_init"))
    assert len(files) == 10, files
    for f in files:
        states = load_init_states(f)
        print(f"[init_states] {f.name}: {states.shape} {states.dtype}")
        assert states.shape[0] == 50


if __name__ == "__main__":
    self_check()
