"""Build hook (everything else is in pyproject.toml): a wheel carries the top-level ``pretrained/``
folder (every ``*.safetensors`` and ``index.json``, nothing else) as ``calm_viz/data/pretrained/``.

``pretrained/`` stays the one source; an editable install copies nothing and reads it in place
(:func:`calm_viz.pretrained.pretrained_dir`). The sdist carries it through MANIFEST.in.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SOURCE = Path(__file__).resolve().parent / "pretrained"
PATTERNS = ("*.safetensors", "index.json")
TARGET = ("calm_viz", "data", "pretrained")
"""Where the pairs land inside the package (calm_viz.pretrained.SHIPPED_DIR)."""


class BuildPyWithPairs(build_py):
    def run(self):
        super().run()
        if self.editable_mode:
            return
        target = Path(self.build_lib, *TARGET)
        self.mkpath(str(target))
        for pattern in PATTERNS:
            for src in sorted(SOURCE.glob(pattern)):
                self.copy_file(str(src), str(target / src.name))


setup(cmdclass={"build_py": BuildPyWithPairs})
