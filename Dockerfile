# handprior service image (CPU). Docker does not run on the project's machines, so
# this file only repeats the README's steps; CI checks the same commands.
#
#   docker build -t handprior .
#   docker run -p 8000:8000 -e HANDPRIOR_API_KEY=change-me handprior
#
# The server listens on 0.0.0.0 inside the container, which it refuses to do
# without an API key: set HANDPRIOR_API_KEY (clients then send
# "Authorization: Bearer KEY"), or HANDPRIOR_ALLOW_PUBLIC=1 to serve without one
# on a network you trust. Every other setting is a HANDPRIOR_* variable too
# (docs/protocol.md, "Server settings"), e.g. -e HANDPRIOR_MAX_SESSIONS=32.
# Many characters on a CPU: -e HANDPRIOR_WORKERS=<cores> (one server process per
# core behind the port; README, "Use").
#
# CUDA variant: build FROM an NVIDIA CUDA runtime image with Python 3.11, e.g.
#   FROM nvidia/cuda:12.8.0-cudnn-runtime-ubuntu24.04
#   RUN apt-get update && apt-get install -y python3.11 python3-pip && ln -s /usr/bin/python3.11 /usr/local/bin/python
# keep the steps below unchanged (pip's default torch wheels for Linux carry CUDA), and
# run with:  docker run --gpus all -e HANDPRIOR_DEVICE=cuda -e HANDPRIOR_API_KEY=... -p 8000:8000 handprior
FROM python:3.11-slim

# A C++ compiler for the compiled denoisers (engine/aot.py; README, speed): the server
# builds them for the host's CPU in the background at its first start and runs eagerly
# until then. Keep them across containers with a volume:
#   docker run -v handprior-cache:/root/.cache/handprior ...
RUN apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY . .
RUN pip install --no-cache-dir .

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz').status != 200)"
CMD ["handprior", "serve", "--host", "0.0.0.0", "--port", "8000"]
