"""Loading a pickle someone handed over: only the globals named up front are resolved, every other one is refused.

A pickle can name any importable callable and have the loader call it (`os.system` included), so the stock
unpickler must never see a user's file. This one maps each allowed (module, name) to the object it stands for,
and raises `RefusedGlobalError`, naming the file and the global, for the rest, before anything is called.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path


class RefusedGlobalError(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list."""


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, file, allowed: dict[tuple[str, str], object], source: str):
        super().__init__(file)
        self._allowed, self._source = allowed, source

    def find_class(self, module: str, name: str):
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise RefusedGlobalError(
                f"{self._source}: refused to load the global {module}.{name}; this file may only use "
                f"{sorted(f'{m}.{n}' for m, n in self._allowed)} (a pickle can run any code it names, so nothing "
                f"else is resolved)") from None


def loads_restricted(data: bytes, allowed: dict[tuple[str, str], object], source: str):
    """The object pickled in `data`, resolving only the `allowed` globals; `source` names it in errors."""
    try:
        return _AllowListUnpickler(io.BytesIO(data), allowed, source).load()
    except RefusedGlobalError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise pickle.UnpicklingError(f"{source}: not a readable pickle ({type(e).__name__}: {e})") from None


def load_restricted(path: Path, allowed: dict[tuple[str, str], object]):
    """The object pickled in the file `path`, resolving only the `allowed` globals."""
    path = Path(path)
    return loads_restricted(path.read_bytes(), allowed, str(path))
