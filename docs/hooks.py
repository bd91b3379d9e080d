"""MkDocs hooks: the pages that are generated from the code and the committed results, so they cannot go stale.

- **Results.** Every ``*.md`` under ``results/`` (each sweep's ``report.md``, the calibration's
  ``calibration.md`` and ``rule.md``, the diagnosis tables) becomes a page under ``results/``, with
  the same folder layout so that the figures a report links (every ``*.png`` under ``results/`` is
  copied beside it) resolve as they do on GitHub; a linked figure is shown, and a report's own
  figures that it does not link (``figure3_cartpole.png``) come first. A relative link to anything
  else (a CSV, a JSON file) becomes plain text naming the committed file. The committed files are
  read, never written.
- **The command line.** ``<!-- icil-cli-reference -->`` in ``cli.md`` becomes every command of the
  typer app with its options (``icil --help`` and each command's ``--help``, as tables).
- **Method options.** ``<!-- icil-method-options: NAME -->`` becomes the table of method NAME's config
  fields and defaults, read from its config dataclass (the values ``--set key=value`` changes).
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import re
from pathlib import Path
from typing import Any

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files
from mkdocs.structure.pages import Page

log = logging.getLogger("mkdocs.hooks.icil")

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
RESULTS_URI = "results"
IMAGE_SUFFIXES = (".png", ".svg", ".jpg", ".jpeg", ".gif")

EXPERIMENTS = {
    "figure3": "Figure 3: every method at the paper's configs, N in {1, 5, 10, 15, 20}, per suite.",
    "figure3-selected": "Figure 3 with each method's config selected on the training environments only.",
    "ablations": "Figure 5: ICIL without each of its loss terms (CartPole).",
    "train-test": "Figure 6: ICIL and BC in the training and test environments.",
    "noise": "Figure 7: k in {3, 6, 9, 12} spurious variables (CartPole, N = 5).",
    "table2": "Table 2 (ICU-Sepsis hospitals): the calibration, the headline, 25 actions, the paper's reading.",
    "diagnosis": "The decomposition: what each suite can show, and the diagnostics behind it.",
    "calibration": "The control suites' calibration: BC and the two references on each variant.",
    "calibrated": "The calibrated benchmark: every method on each suite's chosen variant, 30 runs.",
    "checks": "One-off checks: ValueDICE's budget and normalisation, Acrobot train-test.",
    "quick": "The --quick grids: a smoke check of every command, not the paper's numbers.",
}
EXPERIMENT_ORDER = list(EXPERIMENTS)
"""The order of the results folders in the nav: the order of ``EXPERIMENTS``."""

_SKIPPED_PARTS = {"partial", "curves", "training"}
_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")
# a marker is a line of its own (a marker quoted in prose or code is left alone)
_CLI_MARKER = re.compile(r"^<!-- icil-cli-reference -->$", re.M)
_OPTIONS_MARKER = re.compile(r"^<!-- icil-method-options: ([a-z0-9-]+) -->$", re.M)


# ----------------------------------------------------------------------------------------------
# results pages


def report_sources(results: Path = RESULTS) -> list[Path]:
    """Every Markdown file under ``results/`` that a sweep or a benchmark wrote (not a run's scratch)."""
    if not results.is_dir():
        return []
    sources = [
        path
        for path in results.rglob("*.md")
        if not _SKIPPED_PARTS.intersection(path.relative_to(results).parts[:-1])
    ]
    return sorted(sources, key=_report_order)


def _report_order(path: Path) -> tuple:
    parts = path.relative_to(RESULTS).parts
    rank = EXPERIMENT_ORDER.index(parts[0]) if parts[0] in EXPERIMENT_ORDER else len(EXPERIMENT_ORDER)
    # a folder's report first, then its other tables, then its sub-folders
    return (rank, parts[0], parts[1:-1], path.name != "report.md", path.name)


def page_uri(source: Path) -> str:
    """The docs path of a results file: ``report.md`` is its folder's index page."""
    relative = source.relative_to(RESULTS)
    name = "index.md" if relative.name == "report.md" else relative.name
    return "/".join((RESULTS_URI, *relative.parts[:-1], name))


def page_title(source: Path) -> str:
    """The nav title: the folders below the experiment, without a repeated suite folder."""
    parts = list(source.relative_to(RESULTS).parts[1:])
    if parts and parts[-1] == "report.md":
        parts.pop()
    elif parts:
        parts[-1] = parts[-1].removesuffix(".md")
    if len(parts) > 1 and parts[-1] in parts[:-1]:
        parts.pop()
    return " / ".join(parts) or "report"


def report_markdown(source: Path, pages: set[Path]) -> str:
    """A results file as a page: its own title, where it comes from, and links that resolve."""
    relative = source.relative_to(ROOT).as_posix()
    text = source.read_text(encoding="utf-8")
    lines = text.splitlines()
    title = f"{source.relative_to(RESULTS).parts[0]}: {page_title(source)}"
    if lines and lines[0].startswith("# "):
        heading = lines[0][2:].strip()
        title = title if heading == "Results" else f"{title} — {heading}"  # most reports say only "Results"
        lines = lines[1:]
    note = f"*Generated when the site is built, from the committed `{relative}`.*"
    body = "\n".join(lines)
    body = _LINK.sub(lambda match: _resolve_link(match, source, pages), body)
    return f"# {title}\n\n{note}\n{_unreferenced_figures(source, text)}{body}\n"


def _unreferenced_figures(source: Path, text: str) -> str:
    """A report's own figures that its text does not link (the figure3_*.png beside report.md), shown first."""
    if source.name != "report.md":
        return ""
    figures = [
        image.name
        for image in sorted(source.parent.iterdir())
        if image.suffix.lower() in IMAGE_SUFFIXES and f"({image.name})" not in text
    ]
    return "".join(f"\n![{name}]({name}){{ loading=lazy }}\n" for name in figures)


def _resolve_link(match: re.Match, source: Path, pages: set[Path]) -> str:
    bang, text, target = match.groups()
    if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
        return match.group(0)
    path_part, _, anchor = target.partition("#")
    resolved = (source.parent / path_part).resolve()
    if resolved.suffix.lower() in IMAGE_SUFFIXES and resolved.is_file() and _under(resolved, RESULTS):
        # copied beside the page at the same relative path; a link to a figure shows it
        return f"![{text}]({target}){{ loading=lazy }}"
    if resolved in pages:
        link = _relative_uri(page_uri(source), page_uri(resolved))
        return f"{bang}[{text}]({link}{'#' + anchor if anchor else ''})"
    # a CSV, JSON or other file: name it, since the site does not carry it
    try:
        shown = resolved.relative_to(ROOT).as_posix()
    except ValueError:
        shown = path_part
    return f"{text} (`{shown}`)" if text and text != shown else f"`{shown}`"


def _under(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
    except ValueError:
        return False
    return True


def _relative_uri(from_uri: str, to_uri: str) -> str:
    from_parts, to_parts = from_uri.split("/")[:-1], to_uri.split("/")
    common = 0
    while common < min(len(from_parts), len(to_parts) - 1) and from_parts[common] == to_parts[common]:
        common += 1
    return "/".join([".."] * (len(from_parts) - common) + to_parts[common:])


def results_nav(sources: list[Path]) -> list[Any]:
    """The Results section: the overview, then one group per experiment folder."""
    groups: dict[str, list[dict[str, str]]] = {}
    for source in sources:
        experiment = source.relative_to(RESULTS).parts[0]
        groups.setdefault(experiment, []).append({page_title(source): page_uri(source)})
    nav: list[Any] = [f"{RESULTS_URI}/index.md"]
    for experiment, entries in groups.items():
        nav.append({experiment: entries})
    return nav


def results_index(sources: list[Path]) -> str:
    """The overview page: each experiment, what it is, and its pages."""
    lines = [
        "# Results",
        "",
        "Every table icil has committed, one page per `report.md` (and per calibration or diagnosis",
        "table) under `results/`. The pages are generated when the site is built, so they show what",
        "is committed; `icil report results` redraws the reports and figures from the `results.csv`",
        "files. How each experiment is run and what it says: [Reproducing the paper](../reproducing.md).",
        "",
        "| experiment | what it is | pages |",
        "|---|---|---|",
    ]
    groups: dict[str, list[Path]] = {}
    for source in sources:
        groups.setdefault(source.relative_to(RESULTS).parts[0], []).append(source)
    for experiment, members in groups.items():
        links = ", ".join(
            f"[{page_title(source)}]({_relative_uri(f'{RESULTS_URI}/index.md', page_uri(source))})"
            for source in members
        )
        lines.append(f"| `{experiment}` | {EXPERIMENTS.get(experiment, '')} | {links} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# the command line


def cli_reference() -> str:
    """Every command of ``icil`` with its arguments and options, from the typer app itself."""
    import typer.main

    from icil.cli import app

    # typer ships its own copy of click (typer._click), so the commands are looked at by duck typing
    root = typer.main.get_command(app)
    context_class = type(root.make_context("icil", [], resilient_parsing=True))
    sections: list[str] = []

    def walk(command: Any, path: list[str], parent: Any) -> None:
        context = context_class(command, info_name=path[-1], parent=parent)
        if path != ["icil"] and not getattr(command, "hidden", False):
            sections.append(_command_section(command, context, " ".join(path)))
        if _is_group(command):
            for name in command.list_commands(context):
                sub = command.get_command(context, name)
                if sub is not None and not sub.hidden:
                    walk(sub, [*path, name], context)

    walk(root, ["icil"], None)
    root_context = context_class(root, info_name="icil")
    top = _params_table(root, root_context)
    return f"## icil\n\n{_first_paragraph(root.help)}\n\n{top}\n\n" + "\n\n".join(sections) + "\n"


def _command_section(command: Any, context: Any, name: str) -> str:
    # typer writes an argument's metavar as {name}; --help prints it as NAME
    usage = re.sub(
        r"\{(\w+)\}", lambda m: m.group(1).upper(), " ".join(command.collect_usage_pieces(context))
    )
    parts = [f"## {name}", "", f"```\n{name} {usage}\n```", "", _clean_help(command.help or "")]
    if not _is_group(command):
        parts += ["", _params_table(command, context)]
    return "\n".join(parts)


def _is_group(command: Any) -> bool:
    return hasattr(command, "list_commands")


def _params_table(command: Any, context: Any) -> str:
    rows = ["| argument or option | type | default | what it does |", "|---|---|---|---|"]
    for param in command.get_params(context):
        if getattr(param, "hidden", False) or "--help" in getattr(param, "opts", ()):
            continue
        rows.append(_param_row(param))
    return "\n".join(rows)


def _param_row(param: Any) -> str:
    is_flag = bool(getattr(param, "is_flag", False))
    secondary = list(getattr(param, "secondary_opts", []) or [])
    if param.param_type_name == "argument":
        names = f"`{param.name.upper()}` (argument)"
    else:
        names = ", ".join(f"`{opt}`" for opt in [*param.opts, *secondary])
    kind = "flag" if is_flag else _type_name(param.bare_type())
    if param.required:
        default = "required"
    elif is_flag and secondary:
        default = "" if param.default is None else f"`{param.opts[0] if param.default else secondary[0]}`"
    elif is_flag:
        default = "on" if param.default else "off"
    elif param.default is None or param.default == () or callable(param.default):
        default = ""
    else:
        default = f"`{_show_default(param.default)}`"
    cells = [names, kind, default, _clean_help(getattr(param, "help", None) or "")]
    return "| " + " | ".join(cell.replace("|", "\\|").replace("\n", " ") for cell in cells) + " |"


def _type_name(bare_type: str) -> str:
    """Typer's name of an option's Python type, in words."""
    names = {"str": "text", "int": "integer", "float": "number", "Path": "path", "bool": "yes/no"}
    if bare_type.startswith("list["):
        return f"{names.get(bare_type[5:-1], bare_type[5:-1])}, repeatable"
    return names.get(bare_type, bare_type)


def _show_default(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(str(item) for item in value)
    if isinstance(value, Path):
        return value.as_posix()
    return str(value)


def _clean_help(text: str) -> str:
    """Typer's help with its rich markup and the docstring's paragraph breaks made plain Markdown."""
    text = re.sub(r"\[/?(bold|dim|italic|red|green|yellow|blue|cyan)\]", "", text)
    return text.replace("\b\n", "").replace("\\[", "[").strip()


def _first_paragraph(text: str | None) -> str:
    return _clean_help((text or "").split("\n\n")[0])


# ----------------------------------------------------------------------------------------------
# method options


def method_options(name: str) -> str:
    """The config fields of method ``name``: default, type and the config class that declares it."""
    from icil.methods import get_method

    config_class = get_method(name).Config
    defaults = config_class()
    rows = ["| option (`--set NAME=VALUE`) | default | type | declared by |", "|---|---|---|---|"]
    for field in dataclasses.fields(config_class):
        if field.name.startswith("_"):
            continue
        value = getattr(defaults, field.name)
        shown = _config_value(value)
        kind = field.type if isinstance(field.type, str) else getattr(field.type, "__name__", str(field.type))
        rows.append(
            f"| `{field.name}` | `{shown}` | `{kind}` | `{_declaring_class(config_class, field.name)}` |"
        )
    return "\n".join(rows)


def _config_value(value: Any) -> str:
    """A default as ``--set NAME=VALUE`` writes it: 64,64 for a tuple, true for True, paper for "paper"."""
    if isinstance(value, tuple):
        return ",".join(str(item) for item in value)
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def _declaring_class(config_class: type, field_name: str) -> str:
    for klass in config_class.__mro__:
        if field_name in inspect.get_annotations(klass):
            return klass.__name__
    return config_class.__name__


# ----------------------------------------------------------------------------------------------
# the hooks


def on_config(config: MkDocsConfig) -> MkDocsConfig:
    sources = report_sources()
    for item in config.nav:
        if isinstance(item, dict) and "Results" in item:
            item["Results"] = results_nav(sources)
    return config


def on_files(files: Files, config: MkDocsConfig) -> Files:
    sources = report_sources()
    pages = {source.resolve() for source in sources}
    for source in sources:
        files.append(File.generated(config, page_uri(source), content=report_markdown(source, pages)))
    files.append(File.generated(config, f"{RESULTS_URI}/index.md", content=results_index(sources)))
    if RESULTS.is_dir():
        for image in sorted(RESULTS.rglob("*")):
            skipped = _SKIPPED_PARTS.intersection(image.relative_to(RESULTS).parts[:-1])
            if image.suffix.lower() in IMAGE_SUFFIXES and image.is_file() and not skipped:
                uri = "/".join((RESULTS_URI, *image.relative_to(RESULTS).parts))
                files.append(File.generated(config, uri, abs_src_path=str(image)))
    return files


def on_page_markdown(markdown: str, page: Page, config: MkDocsConfig, files: Files) -> str:
    if _CLI_MARKER.search(markdown):
        markdown = _CLI_MARKER.sub(lambda _: cli_reference(), markdown)
    return _OPTIONS_MARKER.sub(lambda match: method_options(match.group(1)), markdown)
