# HoMeR as microservices:  docker compose up
#   wbc        whole-body controller (CPU; on the robot computer in a real deployment)
#   keypoints  prompt -> pixel -> 3D point (MolMo on a GPU; --backend color needs no weights)
#   policy     HoMeR-Cond keypose + diffusion dense policies (GPU)
#   eval       drives the simulator through the three services and writes results to ./out
# Ports are published on the host's loopback only; inside the compose network the servers
# listen on all interfaces (--host 0.0.0.0) so the other containers can reach them.
# Put checkpoints in ./runs and model weights in ./models (see README: "Running MolMo").

x-gpu: &gpu
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  wbc:
    build: {context: ., dockerfile: services/docker/cpu.Dockerfile}
    image: homer-cpu:latest
    command: ["homer", "wbc", "serve", "--host", "0.0.0.0", "--port", "50051"]
    environment: [HOMER_TOKEN]
    ports: ["127.0.0.1:50051:50051"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.healthcheck", "127.0.0.1:50051"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s

  keypoints:
    <<: *gpu
    build: {context: ., dockerfile: services/docker/gpu.Dockerfile}
    image: homer-gpu:latest
    command: ["homer", "keypoints", "serve", "--host", "0.0.0.0", "--port", "50052",
              "--backend", "${HOMER_KEYPOINT_BACKEND:-molmo}", "--model", "/models/Molmo-7B-D-0924"]
    environment: [HOMER_TOKEN, HF_HUB_OFFLINE=1]
    volumes: ["./models:/models"]
    ports: ["127.0.0.1:50052:50052"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.healthcheck", "127.0.0.1:50052"]
      interval: 10s
      timeout: 5s
      retries: 30
      start_period: 120s

  policy:
    <<: *gpu
    build: {context: ., dockerfile: services/docker/gpu.Dockerfile}
    image: homer-gpu:latest
    command: ["homer", "policy", "serve", "--host", "0.0.0.0", "--port", "50053",
              "--keypose", "/checkpoints/${HOMER_KEYPOSE_RUN:-cube/keypose-cond}",
              "--dense", "/checkpoints/${HOMER_DENSE_RUN:-cube/dense}"]
    environment: [HOMER_TOKEN]
    volumes: ["./runs:/checkpoints:ro"]
    ports: ["127.0.0.1:50053:50053"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.healthcheck", "127.0.0.1:50053"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 60s

  eval:
    image: homer-cpu:latest
    build: {context: ., dockerfile: services/docker/cpu.Dockerfile}
    profiles: [eval]
    command: ["homer", "eval", "--remote", "--task", "${HOMER_TASK:-cube_distractor}", "--episodes", "20",
              "--wbc", "wbc:50051", "--policy-server", "policy:50053", "--keypoints", "keypoints:50052",
              "--prompt", "${HOMER_PROMPT:-green cube}", "--out", "/out"]
    environment: [HOMER_TOKEN]
    volumes: ["./out:/out"]
    depends_on:
      wbc: {condition: service_healthy}
      keypoints: {condition: service_healthy}
      policy: {condition: service_healthy}
