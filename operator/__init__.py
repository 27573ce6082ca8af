"""cbfmix.operator: sources of the human's command (scripted legs, keyboard teleop).

Importable as ``cbfmix.operator`` (setuptools ``package-dir`` maps it to this folder).

This folder sits at the top of the repository, as the design card asks, so when the
repository root is on ``sys.path`` (``python -m pytest`` or ``pip install -e .`` run from a
checkout) a plain ``import operator`` can find this file instead of the standard library's
module. That happens in a clean virtual environment, where nothing imports the standard
``operator`` before the current directory is put on the path (collections does, and then
fails). When loaded under the top-level name ``operator`` this file therefore *becomes* the
standard library's module: it runs the stdlib source in its own namespace and defines nothing
of cbfmix's.
"""

if __name__ == "operator":
    import os as _os
    import sysconfig as _sysconfig

    _path = _os.path.join(_sysconfig.get_path("stdlib"), "operator.py")
    with open(_path, encoding="utf-8") as _f:
        _code = compile(_f.read(), _path, "exec")
    del _os, _sysconfig, _f
    exec(_code)  # noqa: S102 - the standard library's own operator.py, nothing else
    del _code, _path
else:
    from cbfmix.operator.sources import ScriptSource

    __all__ = ["ScriptSource"]
