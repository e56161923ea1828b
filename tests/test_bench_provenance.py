"""The benchmarks' record of which code they measured (experiments.bench.code_digest)."""

import os

from experiments.bench import code_digest


def _tree(root, files):
    for rel, text in files.items():
        path = os.path.join(root, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            f.write(text)


def test_code_digest_follows_the_code_not_other_files(tmp_path):
    root = str(tmp_path)
    _tree(root, {"lib/a.py": "x = 1\n", "lib/sub/b.py": "y = 2\n", "lib/notes.txt": "n"})
    first = code_digest(("lib",), root)
    assert len(first) == 12 and first == code_digest(("lib",), root)
    _tree(root, {"lib/notes.txt": "changed", "other/c.py": "z = 3\n"})
    assert code_digest(("lib",), root) == first  # neither a non-.py file nor another folder
    _tree(root, {"lib/sub/b.py": "y = 3\n"})
    edited = code_digest(("lib",), root)
    assert edited != first
    os.rename(os.path.join(root, "lib/sub/b.py"), os.path.join(root, "lib/sub/c.py"))
    assert code_digest(("lib",), root) != edited  # the same bytes under another name
