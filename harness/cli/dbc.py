"""`lkfmu dbc --doc`: the bus's interface document (docs/bus.md), generated from the DBC."""

from pathlib import Path

from harness.cli.paths import output_file, writing

DEFAULT_DOC = Path("docs") / "bus.md"


def register(commands) -> None:
    sub = commands.add_parser("dbc", help="the bus's interface document, generated from can_dbc/lkfmu.dbc")
    sub.add_argument("--doc", nargs="?", const=str(DEFAULT_DOC), metavar="PATH", required=True,
                     help=f"write the Markdown document to PATH (default {DEFAULT_DOC})")
    sub.set_defaults(func=cmd_dbc)


def cmd_dbc(args) -> int:
    from harness.can.interface_doc import interface_document

    path = output_file(args.doc, "--doc")
    text = interface_document()
    with writing(path, "--doc"):
        path.write_text(text)
    print(f"wrote {path}")
    return 0
