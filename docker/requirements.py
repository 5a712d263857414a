"""Print what `pip install -e .` needs from the index, one requirement a line: the build
backend (pyproject's build-system.requires) and the runtime dependencies. docker/Dockerfile
installs them in a layer of their own, before the sources are copied, so a change of the
code reuses the download."""

import tomllib

with open("pyproject.toml", "rb") as file:
    project = tomllib.load(file)
for requirement in project["build-system"]["requires"] + project["project"]["dependencies"]:
    print(requirement)
