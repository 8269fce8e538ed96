# injected fault for the tests: writing a file whose name is in $RIGSIM_FAULT_ENOSPC fails as on a full disk
import errno
import os
import pathlib
import re

_names = set(filter(None, os.environ.get("RIGSIM_FAULT_ENOSPC", "").split(",")))
if _names:
    import numpy as np

    _savez_compressed, _savez = np.savez_compressed, np.savez
    _write_text = pathlib.Path.write_text

    def _full(file):
        if pathlib.Path(file).name in _names:
            raise OSError(errno.ENOSPC, "No space left on device", str(file))

    def savez_compressed(file, *a, **k):
        _full(file)
        return _savez_compressed(file, *a, **k)

    def savez(file, *a, **k):
        _full(file)
        return _savez(file, *a, **k)

    def write_text(self, *a, **k):
        # a file written whole goes through a temporary .NAME.partial-PID beside it (rigsim.base.files)
        if self.name in _names or re.sub(r"^\.(.*)\.partial-\d+$", r"\1", self.name) in _names:
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return _write_text(self, *a, **k)

    np.savez_compressed, np.savez = savez_compressed, savez
    pathlib.Path.write_text = write_text
