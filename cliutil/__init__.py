"""cliutil: what the three command lines share (``ambd``/``ambctl`` in daemon, ``amb-hil`` in hil_sim).

``cliutil.args``: argparse ``type=`` converters with each command line's own wording, the
one-line-error parser and ``--version`` from the package metadata.  ``cliutil.progress``: the
self-overwriting progress line on a terminal.

It is a leaf, like ``recfile``: it imports nothing of ours (standard library only), so both
``daemon`` and ``hil_sim`` may import it while neither imports the other, and the DSP package
``lms_core`` does not carry argparse code (docs/architecture.md, "Layering";
tests/unit/test_layering.py enforces it).  Not real-time code.
"""
