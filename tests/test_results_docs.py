"""Every results block of the READMEs is what the committed JSON under docs/results/ renders.

``ecopilot results render`` rewrites the blocks; ``--check`` (run here in-process) names each block
and file that disagrees, so a hand edit of a generated figure, or a JSON refreshed without
re-rendering, fails this test.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from services.cli import main
from services.errors import InputError
from services.results import render
from services.results.parts import PARTS, REPO


def _copy_tree(tmp_path: Path) -> Path:
    root = tmp_path / "repo"
    for p in render.doc_files(REPO):
        dst = root / p.relative_to(REPO)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(p, dst)
    shutil.copytree(REPO / "docs" / "results", root / "docs" / "results")
    return root


def test_readmes_agree_with_committed_json():
    assert render.render_all(REPO, check=True) == []


def test_cli_check_passes_on_the_repository(capsys):
    assert main(["results", "render", "--check"]) == 0
    assert "every results block agrees" in capsys.readouterr().out


def test_measured_sections_are_generated_blocks():
    used = {}
    for p in render.doc_files(REPO):
        for name in render.OPEN_RE.findall(p.read_text()):
            used.setdefault(name, []).append(str(p.relative_to(REPO)))
    readme = set(render.OPEN_RE.findall((REPO / "README.md").read_text()))
    assert {"sim_driver_alone", "ident_orders", "ident_second", "ident_bench", "assistance_table_short",
            "readme_levers", "bench_machine", "bench_table"} <= readme
    assist = set(render.OPEN_RE.findall((REPO / "services/assistance/README.md").read_text()))
    assert {"assistance_table", "assistance_ablations", "assistance_seeds", "assistance_quality",
            "assistance_caveats", "assistance_levers"} <= assist
    assert set(render.BLOCKS) == set(used), "every renderer is used by a README, every block has a renderer"


def test_hand_edit_inside_a_block_is_caught(tmp_path, capsys):
    root = _copy_tree(tmp_path)
    readme = root / "README.md"
    text = readme.read_text()
    start = text.index("<!-- results:ident_orders -->")
    end = text.index("<!-- /results -->", start)
    block = text[start:end]
    row = next(line for line in block.splitlines() if line.startswith("| 3 |"))
    cells = row.split(" | ")
    cells[4] = "93.6" if cells[4] != "93.6" else "91.0"        # psi_L at order 3, typed by hand
    readme.write_text(text[:start] + block.replace(row, " | ".join(cells)) + text[end:])

    problems = render.render_all(root, check=True)
    assert problems == ["README.md: block ident_orders differs from what docs/results/ renders "
                        "(run `ecopilot results render`)"]
    assert main(["results", "render", "--check", "--root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "README.md: block ident_orders differs" in out and "1 block(s) disagree" in out

    # render puts the JSON's figures back and touches nothing outside the blocks
    assert main(["results", "render", "--root", str(root)]) == 0
    assert readme.read_text() == text
    assert render.render_all(root, check=True) == []


def test_a_refreshed_json_without_render_is_caught(tmp_path):
    root = _copy_tree(tmp_path)
    path = root / "docs" / "results" / "assistance_compare.json"
    data = json.loads(path.read_text())
    row = next(r for r in data["rows"] if r["label"] == "shared, tuned (nominal)")
    row["T_cont"] += 0.01
    path.write_text(json.dumps(data))
    problems = render.render_all(root, check=True)
    files = {p.split(":")[0] for p in problems}
    assert files == {"README.md", "services/assistance/README.md"}
    assert any("block assistance_table " in p for p in problems)
    assert any("block assistance_quality " in p for p in problems)


def test_room_readme_edit_names_that_file(tmp_path):
    root = _copy_tree(tmp_path)
    p = root / "services" / "assistance" / "README.md"
    text = p.read_text()
    i = text.index("<!-- results:assistance_ablations -->")
    j = text.index("| nominal tuned, no preview |", i)
    p.write_text(text[:j] + "| nominal tuned, no preview | 1.111 |" + text[j + len("| nominal tuned, no preview |"):])
    assert render.render_all(root, check=True) == [
        "services/assistance/README.md: block assistance_ablations differs from what docs/results/ renders "
        "(run `ecopilot results render`)"]


def test_unclosed_or_unknown_block_is_a_one_line_error(tmp_path):
    with pytest.raises(InputError, match=r"^X.md: a `<!-- results:NAME -->` block is not closed"):
        render.render_text("<!-- results:ident_orders -->\n| x |\n", "X.md")
    with pytest.raises(InputError, match=r"^X.md: block nope: block 'nope' is unknown"):
        render.render_text("<!-- results:nope -->\n<!-- /results -->\n", "X.md")


def test_missing_json_names_the_file_and_the_refresh(tmp_path):
    root = _copy_tree(tmp_path)
    (root / "docs" / "results" / "ident_second.json").unlink()
    with pytest.raises(InputError, match=r"ident_second.json: missing; run `ecopilot results render --refresh ident_second`"):
        render.render_all(root, check=True)


def test_committed_json_says_how_it_was_made():
    for part, (name, _, _) in PARTS.items():
        data = json.loads((REPO / "docs" / "results" / name).read_text())
        assert data["command"] and data["generated_utc"].endswith("Z"), part
    bench = json.loads((REPO / "docs" / "results" / "bench.json").read_text())
    assert bench["quick"] is False, "the committed bench is a full run"
    assert bench["sippy_wall_s"] is not None, "the committed bench ran SIPPY"


def test_unknown_refresh_part_is_refused(capsys):
    assert main(["results", "render", "--refresh", "nope", "--check"]) == 2
    assert "--refresh: unknown part 'nope'" in capsys.readouterr().err


def test_make_bench_installs_the_bench_extra():
    make = (REPO / "Makefile").read_text()
    recipe = make[make.index("\nbench:"):].split("\n\n")[0]
    assert '.[test,bench]' in recipe and recipe.index("pip install") < recipe.index("ecopilot bench")
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("sippy-unipi") for d in extras["bench"])


def test_committed_identification_figures_reproduce_from_the_code():
    """The issue: README figures no longer reproduced with the code. The cheap, deterministic parts
    (order 2 of the second experiment, order 3 of the FIT table, about 2 s) are re-run here; when the
    identification changes, `ecopilot results render --refresh ident_orders ident_second` updates both."""
    from services.identification.experiments import fit_by_order, second_experiment

    second = json.loads((REPO / "docs/results/ident_second.json").read_text())
    stored = next(r for r in second["rows"] if r["order"] == 2)
    now = second_experiment(orders=(2,))["rows"][0]
    assert now["driver_torque"] == stored["driver_torque"], "refresh ident_second"
    for k, v in stored["fit_percent"].items():
        assert abs(now["fit_percent"][k] - v) < 0.05, ("refresh ident_second", k)

    orders = json.loads((REPO / "docs/results/ident_orders.json").read_text())
    stored = next(r for r in orders["rows"] if r["order"] == 3)
    now = fit_by_order(orders=(3,))[0]
    for k, v in stored["fit_percent"].items():
        assert abs(now["fit_percent"][k] - v) < 0.05, ("refresh ident_orders", k)
