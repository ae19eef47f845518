# CPU image: every service of the default `docker compose up` (wbc, keypoints with the colour
# backend, the policy server) and the evaluation client, which renders offscreen with MuJoCo
# through EGL (Mesa's software renderer: no GPU needed).
#
# torch is one pinned CPU build (no CUDA libraries); the build fails rather than fall back to
# another torch. TORCH_INDEX_URL is the index that holds that build (the PyTorch CPU index by
# default; services/docker/compose_check.sh can serve a local wheel instead).
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0+cpu
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libopengl0 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*

# A non-root user (uid 1000) for the servers; HOME is writable by any uid so that the eval service
# can run as the host user (compose `user:`) and still write caches (Mesa, matplotlib).
RUN useradd --uid 1000 --user-group --home-dir /home/homer --create-home --shell /usr/sbin/nologin homer \
    && chmod 1777 /home/homer
ENV HOME=/home/homer MUJOCO_GL=egl PYOPENGL_PLATFORM=egl PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# torch first, alone: the largest layer, cached across source changes. The local version label
# (+cpu) exists only on the CPU index, so nothing else can satisfy the pin.
RUN echo "torch==${TORCH_VERSION}" > /etc/homer-constraints.txt \
    && pip install --no-cache-dir --extra-index-url "${TORCH_INDEX_URL}" -c /etc/homer-constraints.txt "torch==${TORCH_VERSION}"

# The project's dependencies (runtime + policy extra) and homer-client's (numpy, grpcio, protobuf)
# from the two pyproject.toml files, before the source, so that editing code does not reinstall
# them; homer-client itself is not on PyPI and comes from packages/ below. The constraint keeps
# the CPU torch.
COPY pyproject.toml ./
COPY packages/homer-client/pyproject.toml ./packages/homer-client/
RUN python -c "import tomllib; load = lambda f: tomllib.load(open(f, 'rb'))['project']; \
p = load('pyproject.toml'); c = load('packages/homer-client/pyproject.toml'); \
print('\n'.join(d for d in c['dependencies'] + p['dependencies'] + p['optional-dependencies']['policy'] if not d.startswith('homer-client')))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -c /etc/homer-constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

COPY README.md ./
COPY packages ./packages
COPY homer ./homer
COPY homer_keypoints ./homer_keypoints
COPY homer_wbc ./homer_wbc
COPY homer_policy ./homer_policy
COPY homer_robot ./homer_robot
COPY services ./services
COPY clients ./clients
COPY protos ./protos
RUN pip install --no-cache-dir --no-deps ./packages/homer-client . \
    && python -c "import torch; assert torch.version.cuda is None, torch.__version__; print('torch', torch.__version__)" \
    && if pip list 2>/dev/null | grep -i '^nvidia-'; then echo 'CUDA packages in the CPU image' >&2; exit 1; fi

USER homer
# Commands run outside /app: there the source folder homer/ would shadow the installed package
# (which maps clients/ and services/ to homer.clients and homer.services).
WORKDIR /home/homer
