# The image of deploy/kuberay/: Ray with avtd-dist installed. Build from the repository root:
#   docker build -f deploy/Dockerfile -t registry.example.com/avtd-dist:0.1.0 .
# Ray's version is the one pyproject pins and rayClusterSpec.rayVersion names (a test keeps them equal).
FROM rayproject/ray:2.61.0-py311-gpu
WORKDIR /home/ray/avtd-dist
# The dependencies first, from pyproject alone: a change to the code reuses this layer.
COPY --chown=ray:users pyproject.toml ./
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
extras = ('ray', 'grpc', 'dmc', 'observability', 'analysis'); \
print('\n'.join(p['dependencies'] + [d for e in extras for d in p['optional-dependencies'][e]]))" > /tmp/requirements.txt \
    && pip install --no-cache-dir "torch==2.13.0" -r /tmp/requirements.txt
COPY --chown=ray:users README.md LICENSE ./
COPY --chown=ray:users avtd_dist ./avtd_dist
COPY --chown=ray:users protos ./protos
RUN pip install --no-cache-dir --no-deps .
WORKDIR /home/ray
