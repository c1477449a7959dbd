"""The README stays true: its commands exist, its schema table is the code's."""
import re
from pathlib import Path

from elsync_rt.cli import build_parser
from elsync_rt.log.schema import schema_markdown

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def test_schema_table_matches_the_code():
    block = README.split("<!-- schema:begin", 1)[1].split("-->", 1)[1].split("<!-- schema:end -->")[0]
    assert block.strip() == schema_markdown().strip()


def test_the_two_commands_are_there():
    assert "pip install -e '.[test]' && python -m pytest" in README
    ci = (Path(__file__).resolve().parent.parent / ".ci" / "run").read_text()
    assert "pip install -e '.[test]' && python -m pytest" in ci


def test_every_elsync_verb_in_the_readme_exists():
    verbs = set(build_parser()._subparsers._group_actions[0].choices)
    used = set(re.findall(r"^elsync ([a-z-]+)", README, flags=re.M)) | set(re.findall(r"`elsync ([a-z-]+)", README))
    assert used and used <= verbs, used - verbs
