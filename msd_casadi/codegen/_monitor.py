"""The change detector of :mod:`msd_casadi.monitoring` as C, beside a module.

:func:`generate_monitor` writes ``<prefix>_monitor.h`` and
``<prefix>_monitor.c`` into the folder of a generated estimator module: the
detector's arithmetic is CasADi's C of
:func:`msd_casadi.monitoring.detector_functions` (the Functions
:class:`~msd_casadi.monitoring.ChangeDetector` evaluates), the control flow
(baseline, ring of recent windows, two crossings, event) is the template's.
The threshold is fixed when generated: it depends on the false-alarm
setting, the window length, the number of parameters, the baseline and the
longest run.
"""

from __future__ import annotations

import hashlib
import os

import casadi as ca

from .._version import __version__
from ..errors import InputError, is_number
from ..monitoring import ChangeDetector, DetectorSettings, detector_functions
from ._generate import GeneratedModule, _refuse_foreign_files
from ._kernels import kernel_sources
from ._render import render

__all__ = ["generate_monitor"]


def generate_monitor(module: GeneratedModule, window, detector=None) -> list:
    """Write the change detector's C into a generated module's folder.

    Parameters
    ----------
    module : GeneratedModule
        From :func:`~msd_casadi.codegen.generate` (its prefix, precision and
        parameter count; ``<prefix>_config.h`` gives the real type).
    window : float
        The estimation window the firmware uses, s (sets the false alarms
        per window, hence the threshold).
    detector : DetectorSettings, optional
        False-alarm rate, baseline and longest run (defaults).

    Returns
    -------
    list of str
        The two files written (``<prefix>_monitor.h``, ``<prefix>_monitor.c``).

    Raises
    ------
    InputError
        A bad window, or a file in the folder that msd_casadi did not write.

    Examples
    --------
    >>> import os, tempfile
    >>> from msd_casadi.codegen import generate, generate_monitor
    >>> with tempfile.TemporaryDirectory() as out:
    ...     mod = generate(dof=2, out_dir=out)
    ...     files = generate_monitor(mod, window=0.5)
    ...     print(sorted(os.path.basename(f) for f in files))
    ['msd_monitor.c', 'msd_monitor.h']
    """
    if not isinstance(module, GeneratedModule):
        raise InputError("generate_monitor needs the GeneratedModule that generate() returned")
    if not (is_number(window) and window > 0):
        raise InputError(f"window must be a length in s > 0, got {window!r}")
    st = detector or DetectorSettings()
    n = int(module.sizes["N_PARAMS"])
    det = ChangeDetector([f"p{i}" for i in range(n)], window=float(window), settings=st)
    single = module.precision == "float"
    lit = "f" if single else ""
    p = module.prefix
    kernels = kernel_sources(detector_functions(n, st.baseline), p, module.precision).rstrip("\n")
    description = "\n".join(
        [
            f"monitor of {module.digest}",
            f"window={float(window)!r}",
            f"settings={st!r}",
            f"threshold2={det.threshold2!r}",
            kernels,
        ]
    )
    digest = hashlib.sha256(description.encode()).hexdigest()[:16]
    values = {
        "p": p,
        "P": p.upper(),
        "N": n,
        "B": st.baseline,
        "L": st.longest,
        "threshold2": f"{det.threshold2!r}{lit}",
        "threshold": f"{det.threshold:.6g}",
        "false_alarms": f"{st.false_alarms_per_hour:g}",
        "window": f"{float(window):g}",
        "banner": render(
            "banner.in", {"version": __version__, "casadi": ca.__version__, "digest": digest}
        ).rstrip("\n"),
        "kernels": kernels,
    }
    files = {f"{p}_monitor.h": render("monitor.h.in", values), f"{p}_monitor.c": ""}
    files[f"{p}_monitor.c"] = render("monitor.c.in", values)
    _refuse_foreign_files(module.directory, files)
    written = []
    for name, text in files.items():
        path = os.path.join(module.directory, name)
        with open(path, "w") as fh:
            fh.write(text)
        written.append(path)
    return written
