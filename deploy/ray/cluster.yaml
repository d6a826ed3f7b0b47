# `ray up` cluster for avtd-dist on AWS: a head node, CPU workers and a GPU worker, every node running
# Ray 2.61.0 on Python 3.11 in Ray's official container image. Run from the repository root:
#   ray get-auth-token --generate          # once: writes ~/.ray/auth_token (token authentication)
#   ray up deploy/ray/cluster.yaml         # first set the EFS file system in initialization_commands
#   ray exec deploy/ray/cluster.yaml 'RAY_AUTH_MODE=token ray status'   # until it lists the GPU node
#   ray dashboard deploy/ray/cluster.yaml &                             # forwards 8265 only
#   export RAY_AUTH_MODE=token             # else the protected cluster refuses the job
#   ray job submit --address http://127.0.0.1:8265 -- <one of metadata.avtd_jobs>
# `ray dashboard` forwards only the dashboard (8265), not the AVTD metrics port: see deploy/README.md.
#
# Placement: Ray places every actor (learners, env worker, replay, evaluator, the SelectorActor with
# its /metrics endpoint) on whichever node has the CPUs/GPUs it asks for free; nothing pins an actor to a
# node type. GPU learners can only go on a gpu_worker; the small actors and CPU learners may land on
# any node, the head included. To keep actors off the head, give it `"CPU": 0` under `resources` and
# `--num-cpus=0` in head_start_ray_commands.
#
# The run directory must be one shared file system mounted at the same path on every node: learners
# write their checkpoints and the replay actor its segments under it from whatever node they run on.
# initialization_commands mount an EFS file system at /mnt/avtd-runs on each host, and docker mounts
# it into the container at the same path; the jobs below write under it.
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

# Setup and start commands run in this container (host networking, so 127.0.0.1 is the node's).
# Keep the tag equal to the ray pin in setup_commands and to deploy/Dockerfile.
docker:
  image: rayproject/ray:2.61.0-py311-cpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - -v /mnt/avtd-runs:/mnt/avtd-runs

head_node_type: head
# No ImageId: the hosts run Ray's default AWS AMI for the region (a Deep Learning AMI with Docker and
# the NVIDIA driver); Python and Ray come from the image above. If the GPU image's CUDA needs a newer
# driver than that AMI has, set node_config.ImageId of gpu_worker to a current Deep Learning Base AMI.
available_node_types:
  head:
    # The driver runs here; actors too, as far as these 4 CPUs go (see "Placement" above).
    resources: {"CPU": 4}
    node_config:
      InstanceType: m6i.2xlarge
  cpu_worker:
    # CPU-bound MuJoCo stepping and CPU learners.
    min_workers: 1
    max_workers: 4
    resources: {"CPU": 32}
    node_config:
      InstanceType: c6i.8xlarge
  gpu_worker:
    # GPU learners: with --service.learner-gpus 0.2 five agents share one GPU. min_workers 1: the service
    # plans its resources from the nodes alive when the job starts and refuses a GPU job on a cluster
    # that has no GPU node yet, so Ray cannot scale this type up from zero for it.
    min_workers: 1
    max_workers: 4
    resources: {"CPU": 8, "GPU": 1}
    node_config:
      InstanceType: g5.2xlarge
    docker:
      worker_image: rayproject/ray:2.61.0-py311-gpu

file_mounts:
  # The repository (ray up runs from its root) and the auth token `ray get-auth-token --generate` wrote.
  "~/avtd-dist": "."
  "~/.ray/auth_token": "~/.ray/auth_token"

# Not synced to the nodes: the virtual environment, run directories, caches, git history, and whatever
# .gitignore lists.
rsync_exclude:
  - .git
  - .venv
  - runs
  - "**/__pycache__"
  - "*.pyc"
  - .pytest_cache
  - .mypy_cache
  - .ruff_cache
  - "*.egg-info"
rsync_filter:
  - .gitignore

# On each host, before docker starts: mount the shared run directory. Replace fs-REPLACE-ME with your
# EFS file system's id (us-west-2, a mount target in each availability zone above, a security group that
# admits NFS (2049) from the nodes); any NFS server mounted at /mnt/avtd-runs works as well.
initialization_commands:
  - sudo mkdir -p /mnt/avtd-runs
  - >-
    mountpoint -q /mnt/avtd-runs || sudo mount -t nfs4
    -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport
    fs-REPLACE-ME.efs.us-west-2.amazonaws.com:/ /mnt/avtd-runs
  # The image's user `ray` (uid 1000, group users) writes the runs.
  - sudo chown 1000:100 /mnt/avtd-runs

setup_commands:
  - pip install -U pip && pip install -e ~/avtd-dist "ray[default]==2.61.0"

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
# Run directories: absolute paths on the shared /mnt/avtd-runs.
metadata:
  avtd_jobs:
    paper-dmc-gpu: >-
      avtd-dist train --preset paper-dmc --backend ray --device cuda --service.learner-gpus 0.2
      --service.learner-cpus 1 --service.metrics-port 9464 --run-dir /mnt/avtd-runs/paper-dmc-fish-swim-s0
      --no-progress
    paper-dmc-cpu: >-
      avtd-dist train --preset paper-dmc --backend ray --service.learner-cpus 4 --service.metrics-port 9464
      --run-dir /mnt/avtd-runs/paper-dmc-fish-swim-cpu-s0 --no-progress
    paper-gym-gpu: >-
      avtd-dist train --preset paper-gym --backend ray --device cuda --service.learner-gpus 0.2
      --service.learner-cpus 1 --service.metrics-port 9464 --run-dir /mnt/avtd-runs/paper-gym-hopper-s0
      --no-progress
