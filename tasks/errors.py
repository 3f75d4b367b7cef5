"""The project's error classes for input a person can fix.

Every error the pipeline raises about its inputs (a dataset, a labels file, ``params.yaml``, an output
folder, a manifest) derives from :class:`EspadaError` and names the file, episode, column or key and
what was expected. The CLI prints such an error as one line without a traceback (``-v`` adds it);
anything else is a bug and is shown with its traceback.
"""

from __future__ import annotations


class EspadaError(Exception):
    """Bad input or a refused request: the message says what to change."""


class InputError(EspadaError, ValueError):
    """An input is malformed or inconsistent (a ``ValueError`` for code that catches those)."""


class MissingInputError(EspadaError, FileNotFoundError):
    """An input file or folder is absent (a ``FileNotFoundError`` for code that catches those)."""
