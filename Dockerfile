# One image for worldsim, every agent and (where no registry is reachable) the router;
# docker-compose.yml picks the command.
# BASE: any image with Python >= 3.10 whose `pip` installs into an environment on PATH.
# The default is the official slim image; .ci/containers_test.py builds a local stand-in
# (Debian minbase + python3-venv, `pip` from /opt/venv) where no registry can be reached.
ARG BASE=python:3.11-slim
FROM ${BASE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
# the dependencies first, in a layer that only pyproject.toml invalidates: a change to
# the source or the README rebuilds in seconds
COPY pyproject.toml ./
RUN python -c "import subprocess, sys, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
subprocess.check_call([sys.executable, '-m', 'pip', 'install', '--no-cache-dir', *deps])"
COPY README.md LICENSE ./
COPY protocol ./protocol
COPY geometry ./geometry
COPY control ./control
COPY bus ./bus
COPY agentd ./agentd
COPY worldsim ./worldsim
COPY tools ./tools
COPY benchmarks ./benchmarks
COPY viscover ./viscover
COPY scenarios ./scenarios
RUN pip install --no-cache-dir .
CMD ["viscover", "--help"]
