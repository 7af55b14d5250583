"""The ``gpfactors`` command (also ``python -m gpfactors``).

Each verb lives in its own module ``gpfactors.commands.<verb>`` that defines
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``, and optionally
``FLAGS``: the names of library arguments that the verb's flags feed (``{"n_side":
"--nodes"}``), for error messages, or ``flags_for(args)`` returning them where they
depend on the command line. Modules are imported lazily, so ``gpfactors --help``
stays fast and one verb's heavy imports (torch, pybullet) do not slow down another.

The command line belongs to the ``sim`` extra: every verb reads or makes data through
``gpfactors.sim`` and most of them plot, so before a verb's module is imported the
command checks that the extra's packages are installed (without importing them) and
otherwise exits with status 2 and one line on stderr naming ``pip install
"gpfactors[sim]"``. ``gpfactors --help`` works without the extra and lists every verb.

One voice for every verb, kept here:

- errors are one line on stderr, ``gpfactors VERB: error: MESSAGE``: a bad command line
  (argparse) and a ``ValueError`` from the verb (bad input; the package's
  ``NumericalError`` and ``BadFileError`` are ones) or an ``OSError`` (a file) exit with
  status 2; another
  exception raised by the package (a cloth simulation that blew up) exits with 1. A
  message that starts with a library argument's name (``latent_dim: ...``) is given the
  flag as typed (``--latent-dim: ...``), and numpy scalar reprs (``np.float64(0.5)``)
  are printed as numbers;
- every help shows the defaults;
- progress bars only where stderr is a terminal: elsewhere (a pipe, a file, a test) the
  verbs run as with ``--no-progress``.

``GPFACTORS_TRACEBACK=1`` in the environment lets the exceptions through instead, with
their tracebacks (for a bug report).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import re
import sys

from gpfactors import __version__
from gpfactors.errors import BadFileError

# verb -> module under gpfactors.commands (module names avoid clashing with builtins)
VERBS = {
    "demo": "demo",
    "simulate": "simulate",
    "train": "train",
    "evaluate": "evaluate",
    "replay": "replay",
    "imitate": "imitate",
    "mpc": "mpc",
}

#: the packages of the ``sim`` extra, which every verb needs
SIM_EXTRA = ("pybullet", "matplotlib")
_INSTALL_SIM = 'pip install "gpfactors[sim]"'


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Adds ``(default: X)`` to an option's help unless the help already speaks of its
    default, or the default is ``None`` / ``False`` (an absent option or an off switch)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text.lower() or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that shows defaults and reports a bad command line in one line."""

    def __init__(self, *args, formatter_class=HelpFormatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def error(self, message):
        # "gpfactors simulate cloth" reports as its verb, "gpfactors simulate"
        self.exit(2, f"{' '.join(self.prog.split()[:2])}: error: {message}\n")


def missing_sim_packages() -> list[str]:
    """The packages of the ``sim`` extra that are not installed (found without importing them)."""
    return [name for name in SIM_EXTRA if importlib.util.find_spec(name) is None]


def _sim_extra_error(verb: str, missing: list[str]) -> str:
    return (f"gpfactors {verb}: error: {' and '.join(missing)} not installed; the command line needs "
            f'the "sim" extra: {_INSTALL_SIM}')


def _load(verb: str):
    """The verb's module; ``None`` where it does not exist; ``"sim"`` where it needs the missing extra."""
    try:
        return importlib.import_module(f"gpfactors.commands.{VERBS[verb]}")
    except ModuleNotFoundError as err:
        if err.name == f"gpfactors.commands.{VERBS[verb]}":
            return None
        if err.name is not None and err.name.split(".")[0] in SIM_EXTRA:
            return "sim"
        raise


def flags_of(parser: argparse.ArgumentParser) -> dict[str, str]:
    """``dest -> flag as typed`` of every option of ``parser`` and of its sub-commands
    (the first long option string; a positional's metavar)."""
    flags: dict[str, str] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                flags.update(flags_of(sub))
        elif action.option_strings:
            longs = [s for s in action.option_strings if s.startswith("--")]
            flags.setdefault(action.dest, (longs or action.option_strings)[0])
        elif action.dest != argparse.SUPPRESS:
            flags.setdefault(action.dest, action.metavar or action.dest)
    flags.pop("help", None)
    return flags


_LEADING_NAME = re.compile(r"^([A-Za-z_][\w.]*): ")
_NUMPY_SCALAR = re.compile(r"\bnp\.(?:float|int|uint|bool|complex|str_)\w*\(([^()]*)\)")


def error_message(err: BaseException, flags: dict[str, str]) -> str:
    """One line for ``err``: a leading library argument name replaced by its flag
    (``flags``: name -> flag), numpy scalar reprs by their value. A ``BadFileError``'s
    message names its file and is kept as it is."""
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        text = f"{err.filename}: {err.strerror}"
    else:
        text = str(err) or type(err).__name__
    match = None if isinstance(err, BadFileError) else _LEADING_NAME.match(text)
    if match and match.group(1) in flags:
        text = f"{flags[match.group(1)]}: {text[match.end():]}"
    text = _NUMPY_SCALAR.sub(r"\1", text)
    return " ".join(text.split())  # one line


def build_parser(wanted: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``wanted`` set, only that verb's module is imported."""
    parser = Parser(
        prog="gpfactors",
        description="Nonparametric factors for GTSAM: GP dynamics, NBP, mixtures of GP experts.",
    )
    parser.add_argument("--version", action="version", version=f"gpfactors {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb in VERBS:
        if wanted in VERBS and verb != wanted:
            sub.add_parser(verb)
            continue
        module = _load(verb)
        if module is None:
            continue
        if module == "sim":  # listed in the help; running it reports the missing extra
            sub.add_parser(verb, help=f'needs the "sim" extra: {_INSTALL_SIM}')
            continue
        p = sub.add_parser(verb, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run, _flags=flags_of(p), _module=module)
    return parser


def _progress_on_a_terminal(args: argparse.Namespace) -> None:
    """Turn the verb's progress bars off where stderr (where they draw) is no terminal."""
    if getattr(args, "no_progress", True) is False:
        isatty = getattr(sys.stderr, "isatty", None)
        if not (callable(isatty) and isatty()):
            args.no_progress = True


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in VERBS:
        missing = missing_sim_packages()
        if missing:
            print(_sim_extra_error(argv[0], missing), file=sys.stderr)
            return 2
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 0 if args.verb is None else 2
    _progress_on_a_terminal(args)
    prog = f"gpfactors {args.verb}"
    flags_for = getattr(args._module, "flags_for", None)
    flags = {**args._flags, **(flags_for(args) if flags_for else getattr(args._module, "FLAGS", {}))}
    if os.environ.get("GPFACTORS_TRACEBACK", "") not in ("", "0"):
        return int(args._run(args) or 0)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as err:  # bad input: a flag's value, a file
        print(f"{prog}: error: {error_message(err, flags)}", file=sys.stderr)
        return 2
    except Exception as err:  # the package's own failures (not bugs elsewhere): one line, status 1
        if not type(err).__module__.startswith("gpfactors."):
            raise
        print(f"{prog}: error: {error_message(err, flags)}", file=sys.stderr)
        return 1
