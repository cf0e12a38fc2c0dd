"""Run a script against another checkout's ``lasil_pyg`` instead of the editable install.

Usage: ``python tree_python.py TREE SCRIPT [ARGS...]``. A plain ``PYTHONPATH=TREE`` still
imports the editable install's package (its finder runs first), so this drops that finder,
links TREE's top-level ``models``, ``datamodules``, ``callbacks`` and ``configs`` into
``TREE/lasil_pyg`` (as the installed package maps them) and checks which package was
imported before running SCRIPT.
"""

import os
import runpy
import sys

tree, script = os.path.abspath(sys.argv[1]), sys.argv[2]
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()
                    and "editable" not in type(f).__module__.lower()]
for name in ("models", "datamodules", "callbacks", "configs"):
    link = os.path.join(tree, "lasil_pyg", name)
    if not os.path.exists(link):
        os.symlink(os.path.join(tree, name), link)
sys.path.insert(0, tree)
sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
import lasil_pyg  # noqa: E402  (after the path changes above, on purpose)

if not lasil_pyg.__file__.startswith(tree):
    raise SystemExit(f"imported {lasil_pyg.__file__}, not the package of {tree}")
print("lasil_pyg from", os.path.dirname(lasil_pyg.__file__), flush=True)
sys.argv = [script, *sys.argv[3:]]
runpy.run_path(script, run_name="__main__")
