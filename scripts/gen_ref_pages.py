"""Generate the API reference pages and mirror the example figures (run by mkdocs-gen-files).

One page per module of ``gtpslam_env``, ``estimators`` and ``agents``, found by walking the
packages, so a module that is added, moved or split is picked up without editing the docs;
``reference/SUMMARY.md`` is the navigation for mkdocs-literate-nav. The committed example
figures (``examples/**/*.png|svg``) are copied into the site under ``examples/`` so that the
pages can show them (see ``scripts/mkdocs_hooks.py`` for how their links are written).
"""

from __future__ import annotations

from pathlib import Path

import mkdocs_gen_files

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("gtpslam_env", "estimators", "agents")

nav = mkdocs_gen_files.Nav()
for package in PACKAGES:
    for path in sorted((ROOT / package).rglob("*.py")):
        module = path.relative_to(ROOT).with_suffix("")
        parts = tuple(module.parts)
        if parts[-1] == "__main__":
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
            doc_path = Path(*parts, "index.md")
        else:
            doc_path = module.with_suffix(".md")
        nav[parts] = doc_path.as_posix()
        with mkdocs_gen_files.open(Path("reference", doc_path), "w") as fd:
            fd.write(f"# `{'.'.join(parts)}`\n\n::: {'.'.join(parts)}\n")
        mkdocs_gen_files.set_edit_path(Path("reference", doc_path), path.relative_to(ROOT))

with mkdocs_gen_files.open("reference/index.md", "w") as fd:
    fd.write(
        "# API reference\n\nGenerated from the docstrings, one page per module: "
        + ", ".join(f"[`{p}`]({p}/index.md)" for p in PACKAGES)
        + ". `gtpslam_env` is the model, the simulator, the environments, the solver, the benchmark"
        " and the command line; `estimators` the estimator plugins and their registry; `agents` the"
        " drivers.\n"
    )
with mkdocs_gen_files.open("reference/SUMMARY.md", "w") as nav_file:
    nav_file.write("* [Overview](index.md)\n")
    nav_file.writelines(nav.build_literate_nav())

for figure in sorted((ROOT / "examples").rglob("*")):
    if figure.suffix in {".png", ".svg"} and "experiments" not in figure.parts:
        with mkdocs_gen_files.open(figure.relative_to(ROOT).as_posix(), "wb") as fd:
            fd.write(figure.read_bytes())
