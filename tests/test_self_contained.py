"""The repository stands alone: nothing it runs reads the shared folder beside a clone."""

import re
import subprocess

from conftest import REPO, TEST_DATA

# A path into the folder that sits beside the clone in the developers' workplace, spelled as code
# would spell it: a relative path up one folder into it, parent / "shared", parents[N] / "shared", or
# the absolute path of the workplace.
_OUTSIDE = re.compile(r"""\.\./shared|/work/shared|(parent|parents\[\d\])\s*/\s*["']shared["']""")


def _tracked(*patterns: str) -> list[str]:
    out = subprocess.run(["git", "ls-files", "--", *patterns], cwd=REPO, capture_output=True, text=True, check=True)
    return [line for line in out.stdout.splitlines() if line]


def test_no_source_test_or_benchmark_file_reads_the_shared_folder():
    files = _tracked("*.py", "*.toml", "*.cfg", "*.sh", "Makefile", ".ci/*", "docker/*")
    assert len(files) > 50, "git ls-files found too few files to judge"
    hits = [
        f"{path}:{n}: {line.strip()}"
        for path in files
        for n, line in enumerate((REPO / path).read_text(errors="replace").splitlines(), 1)
        if _OUTSIDE.search(line) and path != "tests/test_self_contained.py"
    ]
    assert not hits, "files that read outside the repository:\n" + "\n".join(hits)


def test_the_pattern_catches_the_ways_code_spells_it():
    for line in [
        'p = REPO.parent / "shared" / "data"',
        "open('.." + "/shared/data/x')",
        'Path(__file__).resolve().parents[3] / "shared"',
        'p = "/work/shared/data"',
    ]:
        assert _OUTSIDE.search(line), line
    assert not _OUTSIDE.search('TEST_DATA = REPO / "tests" / "data"')


def test_every_data_file_is_tracked_and_listed_with_its_origin():
    readme = (TEST_DATA / "README.md").read_text()
    data = [p for p in _tracked("tests/data/*") if p.endswith((".ngc", ".json"))]
    assert len(data) >= 14
    for path in data:
        rel = path.removeprefix("tests/data/")
        folder, name = rel.split("/", 1)
        # The table names files one by one, or a family as "nurbs/linuxcnc_G6.2_*.json".
        stem = name.split("_")[0] + "_" + name.split("_")[1] if name.count("_") >= 2 else name
        assert rel in readme or f"{folder}/{stem}" in readme or name in readme, f"{rel} is not in tests/data/README.md"
