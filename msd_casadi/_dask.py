"""A Dask client for the parts that can run on a cluster (the Monte Carlo,
identify of many records): dask.distributed stays an optional dependency."""

from __future__ import annotations

import contextlib

from .errors import InputError


@contextlib.contextmanager
def dask_client(scheduler, missing: str):
    """``(client, as_completed)`` for ``scheduler``: a ``distributed.Client``
    used as it is, or an address connected to here and closed on exit.

    ``missing`` is the message when dask.distributed is not installed; an
    address that cannot be reached is an InputError naming it."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError(missing) from None
    own = not isinstance(scheduler, Client)
    if own:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler {scheduler!r}: {exc}") from None
    else:
        client = scheduler
    try:
        yield client, as_completed
    finally:
        if own:
            client.close()
