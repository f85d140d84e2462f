"""recordings: the kneerig recording format and everything that reads or writes it.

One record walker (:mod:`recordings.walker`) under every reader, the writer, ``check``,
``recover``, ``info``, the catalog of a directory of recordings and the importers of other labs'
files (simVITRO / Open Knee(s), :mod:`recordings.simvitro`). The format is documented in
``recordings/README.md``; the bundled reference recording sits beside this package.
"""
