"""``layla completion SHELL``: the shell code that completes ``layla`` commands and options."""

from __future__ import annotations

import argparse

from .common import CommandError

SHELLS = ("bash", "zsh", "fish", "tcsh", "powershell")

EPILOG = """\
examples:
  eval "$(layla completion bash)"                       # this shell
  layla completion bash > ~/.local/share/bash-completion/completions/layla   # every new shell
  layla completion zsh > "${fpath[1]}/_layla"
  layla completion fish > ~/.config/fish/completions/layla.fish

The same as argcomplete's own 'register-python-argcomplete layla'. Completing runs 'layla' with
argcomplete's variables set: it builds every command's parser, prints the candidates and exits
(a command run by hand never imports argcomplete)."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "completion",
        help="print the shell code for tab completion of layla (argcomplete)",
        description="Print the code that makes SHELL complete layla's commands, options and their "
        "choices on Tab (argcomplete). Load it in your shell's start-up file.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("shell", nargs="?", default="bash", choices=SHELLS, help="the shell (default bash)")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        import argcomplete
    except ImportError:
        raise CommandError("shell completion needs argcomplete: pip install argcomplete") from None
    print(argcomplete.shellcode(["layla"], shell=args.shell), end="")
    return 0
