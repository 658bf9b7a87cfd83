"""Everything is in pyproject.toml except one file: the ``.pth`` line that registers the ``robustbench/``
Gymnasium ids in every program (robustbench_rl.gymnasium_plugin), placed at the top of site-packages."""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = "robustbench_rl-gymnasium.pth"


class BuildPyWithPth(build_py):
    def run(self) -> None:
        super().run()
        # an editable wheel takes only what lies in its unpacked directory (the install command's lib)
        lib = self.get_finalized_command("install").install_lib if self.editable_mode else self.build_lib
        self.copy_file(PTH, str(Path(lib, PTH)), preserve_mode=False)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib, PTH))]


setup(cmdclass={"build_py": BuildPyWithPth})
