# One image for worldsim and every agent (docker-compose.yml picks the command).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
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
