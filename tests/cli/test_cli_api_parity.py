"""The command line and the library are one: every option of every subcommand is a keyword of the command's
workflow function (softseg.workflows, which softseg.api re-exports) with the same name (the option's long
spelling, dashes as underscores; a positional's name; :data:`KEYWORD_EXCEPTIONS` the documented others) and the
same default, and every keyword of the function but the library's own (:data:`LIBRARY_ONLY`) is an option.  The
checker is seen to fail on a synthetic parser.
"""

from __future__ import annotations

import argparse
import inspect

from softseg import api, cli

#: (command, option) -> keyword, where the keyword is not the option's name with dashes as underscores
#: (none today: ``--out-file`` is ``out_file``, ``--no-workspace`` ``no_workspace``, ``--json`` ``json``).
KEYWORD_EXCEPTIONS: dict[tuple[str, str], str] = {}
#: keywords of the workflow functions that no option sets: where the lines go, and the library's switches
LIBRARY_ONLY = ("say", "progress", "write")


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    if "func" in parser._defaults:  # noqa: SLF001 (argparse's)
        yield " ".join(path), parser
    for action in parser._actions:  # noqa: SLF001
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            for name, p in action.choices.items():
                yield from _commands(p, (*path, name))


def _keyword(command: str, action: argparse.Action) -> str:
    if not action.option_strings:
        return action.dest
    option = max(action.option_strings, key=len)
    return KEYWORD_EXCEPTIONS.get((command, option), option.lstrip("-").replace("-", "_"))


def parity_problems(parser: argparse.ArgumentParser) -> list[str]:
    """One line per option without its keyword, per default that differs, per keyword without its option."""
    problems = []
    for command, p in _commands(parser):
        fn = p._defaults["func"]  # noqa: SLF001
        params = inspect.signature(fn).parameters
        seen = set()
        for action in p._actions:  # noqa: SLF001
            if isinstance(action, argparse._HelpAction):  # noqa: SLF001
                continue
            old = action.help == argparse.SUPPRESS          # an old spelling: stores into its new option's keyword
            name = action.dest if old else _keyword(command, action)
            what = f"{command} {max(action.option_strings, key=len) if action.option_strings else action.dest}"
            if name not in params:
                problems.append(f"{what}: no keyword {name} of {fn.__name__}")
                continue
            if name != action.dest:
                problems.append(f"{what}: stored as {action.dest}, the keyword is {name}")
            seen.add(name)
            if old:
                continue
            default = params[name].default
            required = action.required or (not action.option_strings and action.nargs is None)
            if required != (default is inspect.Parameter.empty):
                problems.append(f"{what}: {'required' if required else 'optional'}, keyword {name} "
                                f"{'has no default' if default is inspect.Parameter.empty else 'has a default'}")
            elif not required and (action.default != default or type(action.default) is not type(default)):
                problems.append(f"{what}: default {action.default!r}, keyword {name} defaults to {default!r}")
        for name in params:
            if name not in seen and name not in LIBRARY_ONLY:
                problems.append(f"{command}: keyword {name} of {fn.__name__} is no option")
    return problems


def test_every_option_is_a_keyword_of_its_workflow_with_the_same_default():
    assert parity_problems(cli.build_parser()) == []


def test_every_command_runs_a_workflow_the_api_exposes():
    commands = dict(_commands(cli.build_parser()))
    assert {"cosim", "design", "identify", "report", "sweep", "envelope", "rig virtual", "rig excite", "deploy",
            "accel build", "accel status", "fmu build", "plot"} <= set(commands)
    for command, p in commands.items():
        fn = p._defaults["func"]  # noqa: SLF001
        assert fn.__module__.startswith("softseg.workflows."), command
        module = getattr(api.workflows, fn.__module__.rsplit(".", 1)[1])
        assert getattr(module, fn.__name__) is fn, command
        if fn.__name__ not in ("identify", "design", "report", "sweep"):   # the api's own functions of those names
            assert getattr(api, fn.__name__) is fn and fn.__name__ in api.__all__, command
        doc = inspect.getdoc(fn) or ""
        assert "Parameters" in doc and "Returns" in doc, command


def test_a_missing_keyword_a_wrong_default_and_an_unused_keyword_are_found():
    def work(*, out=None, seed=1, plan, extra=False, say=print):
        """A workflow whose keywords disagree with its options."""

    ap = argparse.ArgumentParser(prog="x")
    sub = ap.add_subparsers(dest="command")
    p = sub.add_parser("run")
    p.set_defaults(func=work)
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plan-dir", dest="plan")
    p.add_argument("--missing-one", action="store_true")
    assert parity_problems(ap) == [
        "run --seed: default 0, keyword seed defaults to 1",
        "run --plan-dir: no keyword plan_dir of work",
        "run --missing-one: no keyword missing_one of work",
        "run: keyword plan of work is no option",
        "run: keyword extra of work is no option",
    ]
    KEYWORD_EXCEPTIONS[("run", "--plan-dir")] = "plan"   # the documented exception: then only its default
    try:
        assert parity_problems(ap)[1] == "run --plan-dir: optional, keyword plan has no default"
    finally:
        del KEYWORD_EXCEPTIONS[("run", "--plan-dir")]

    def fixed(*, out=None, seed=0, missing_one=False, plan=None, say=print):
        """The same workflow, agreeing (with the exception's keyword)."""

    p.set_defaults(func=fixed)
    KEYWORD_EXCEPTIONS[("run", "--plan-dir")] = "plan"
    try:
        assert parity_problems(ap) == []
    finally:
        del KEYWORD_EXCEPTIONS[("run", "--plan-dir")]
