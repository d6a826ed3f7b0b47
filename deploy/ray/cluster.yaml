# `ray up` cluster for avtd-dist on AWS: a head node, CPU workers (env worker, replay, evaluator)
# and GPU workers (learners). Run from the repository root:
#   ray get-auth-token --generate          # once: writes ~/.ray/auth_token (token authentication)
#   ray up deploy/ray/cluster.yaml
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- <one of metadata.avtd_jobs>
# (`ray dashboard deploy/ray/cluster.yaml` forwards 8265 and the metrics port to this machine.)
cluster_name: avtd-dist

max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

head_node_type: head
# No ImageId: Ray launches its default deep-learning AMI of the region; set one to pin the image.
available_node_types:
  head:
    # The SelectorActor (and its Prometheus endpoint) lives here; no learner is placed on the head.
    resources: {"CPU": 4}
    node_config:
      InstanceType: m6i.2xlarge
  cpu_worker:
    # Env worker, replay and evaluator: CPU-bound MuJoCo stepping.
    min_workers: 1
    max_workers: 4
    resources: {"CPU": 32}
    node_config:
      InstanceType: c6i.8xlarge
  gpu_worker:
    # Learners: with --service.learner-gpus 0.2 five agents share one GPU.
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 8, "GPU": 1}
    node_config:
      InstanceType: g5.2xlarge

file_mounts:
  # The repository (ray up runs from its root) and the auth token `ray get-auth-token --generate` wrote.
  "~/avtd-dist": "."
  "~/.ray/auth_token": "~/.ray/auth_token"

setup_commands:
  - pip install -U pip && pip install -e ~/avtd-dist

head_start_ray_commands:
  - ray stop
  # Token authentication: everyone who can reach 8265 could otherwise submit code to the cluster.
  - >-
    ulimit -n 65536; RAY_AUTH_MODE=token ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1 --metrics-export-port=8080

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --metrics-export-port=8080

# Ray ignores `metadata`; the jobs this cluster is sized for, checked by tests/observability/test_deploy.py.
metadata:
  avtd_jobs:
    paper-dmc-gpu: >-
      avtd-dist train --preset paper-dmc --backend ray --device cuda --service.learner-gpus 0.2
      --service.learner-cpus 1 --service.metrics-port 9464 --run-dir runs/paper-dmc-fish-swim-s0 --no-progress
    paper-dmc-cpu: >-
      avtd-dist train --preset paper-dmc --backend ray --service.learner-cpus 4 --service.metrics-port 9464
      --run-dir runs/paper-dmc-fish-swim-cpu-s0 --no-progress
    paper-gym-gpu: >-
      avtd-dist train --preset paper-gym --backend ray --device cuda --service.learner-gpus 0.2
      --service.learner-cpus 1 --service.metrics-port 9464 --run-dir runs/paper-gym-hopper-s0 --no-progress
