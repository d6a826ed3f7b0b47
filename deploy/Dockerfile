# The image of deploy/kuberay/: Ray with avtd-dist installed. Build from the repository root:
#   docker build -f deploy/Dockerfile -t registry.example.com/avtd-dist:0.1.0 .
# The Ray version must match rayClusterSpec.rayVersion in the RayJob.
FROM rayproject/ray:2.60.0-py311-gpu
WORKDIR /home/ray/avtd-dist
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users avtd_dist ./avtd_dist
COPY --chown=ray:users protos ./protos
RUN pip install --no-cache-dir .
WORKDIR /home/ray
