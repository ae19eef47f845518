# HoMeR as microservices, on CPU:  docker compose up
#   wbc        whole-body controller
#   keypoints  prompt -> pixel -> 3D point (the colour backend; --preload: healthy only once it works)
#   policy     HoMeR-Cond keypose + diffusion dense policies (the shipped cube_cond_cpu by default)
#   eval       (profile eval) drives the simulator through the three services, results in ./out
# GPU and MolMo:  docker compose -f docker-compose.yml -f compose.gpu.yaml up
# Ports are published on the host's loopback only; inside the compose network the servers
# listen on all interfaces (--host 0.0.0.0) so the other containers can reach them.
# Environment: HOMER_KEYPOSE_RUN / HOMER_DENSE_RUN (checkpoint folders under ./runs),
# HOMER_TASK, HOMER_EPISODES, HOMER_PROMPT, HOMER_OUT, HOMER_UID / HOMER_GID, HOMER_TOKEN.

x-cpu-image: &cpu-image
  build:
    context: .
    dockerfile: services/docker/cpu.Dockerfile
    args:
      TORCH_INDEX_URL: "${HOMER_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}"
  image: homer-cpu:latest

x-server: &server
  restart: unless-stopped
  environment: [HOMER_TOKEN]

services:
  wbc:
    <<: [*cpu-image, *server]
    command: ["homer", "wbc", "serve", "--host", "0.0.0.0", "--port", "50051"]
    ports: ["127.0.0.1:50051:50051"]
    healthcheck:
      test: ["CMD", "python", "-m", "homer.services.healthcheck", "127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  keypoints:
    <<: [*cpu-image, *server]
    command: ["homer", "keypoints", "serve", "--host", "0.0.0.0", "--port", "50052",
              "--backend", "color", "--preload"]
    ports: ["127.0.0.1:50052:50052"]
    healthcheck:
      test: ["CMD", "python", "-m", "homer.services.healthcheck", "127.0.0.1:50052"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  policy:
    <<: [*cpu-image, *server]
    # Relative paths resolve in working_dir, the mounted ./runs: HOMER_KEYPOSE_RUN=cube/keypose-cond
    # loads /checkpoints/cube/keypose-cond; unset, the absolute default is the policy shipped in the image.
    working_dir: /checkpoints
    command: ["homer", "policy", "serve", "--host", "0.0.0.0", "--port", "50053",
              "--keypose", "${HOMER_KEYPOSE_RUN:-/app/homer_policy/pretrained/cube_cond_cpu/keypose}",
              "--dense", "${HOMER_DENSE_RUN:-/app/homer_policy/pretrained/cube_cond_cpu/dense}"]
    volumes: ["./runs:/checkpoints:ro"]
    ports: ["127.0.0.1:50053:50053"]
    healthcheck:
      test: ["CMD", "python", "-m", "homer.services.healthcheck", "127.0.0.1:50053"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 60s

  eval:
    <<: *cpu-image
    profiles: [eval]
    # The evaluation runs as HOMER_UID:HOMER_GID (default 1000:1000; set them to `id -u` / `id -g`),
    # so that ./out and its files belong to the host user. The entry point starts as root only to
    # hand an ./out the engine has just created (empty, root-owned) to that user, then drops to it.
    user: root
    entrypoint: ["sh", "/app/services/docker/as_host_user.sh"]
    # An empty --prompt means the task's own prompt.
    command: ["homer", "eval", "--remote", "--task", "${HOMER_TASK:-cube_distractor}",
              "--episodes", "${HOMER_EPISODES:-20}", "--prompt", "${HOMER_PROMPT:-}",
              "--wbc", "wbc:50051", "--policy-server", "policy:50053", "--keypoints", "keypoints:50052",
              "--out", "/out"]
    environment: [HOMER_TOKEN, "HOMER_UID=${HOMER_UID:-1000}", "HOMER_GID=${HOMER_GID:-1000}"]
    volumes: ["${HOMER_OUT:-./out}:/out"]
    depends_on:
      wbc: {condition: service_healthy}
      keypoints: {condition: service_healthy}
      policy: {condition: service_healthy}
