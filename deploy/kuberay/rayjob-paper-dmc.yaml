# KubeRay RayJob: the paper-dmc preset (fish-swim, the paper's 5 agents, UTD 9, 1M steps) on a
# RayCluster with a CPU and a GPU worker group, exporting AVTD's Prometheus metrics from the pod Ray
# places the SelectorActor on (the head or a worker; every pod declares the port and scrape settings).
#
#   kubectl create secret generic avtd-ray-auth --from-literal=auth_token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay/rayjob-paper-dmc.yaml -f deploy/kuberay/podmonitor.yaml
#
# The image is deploy/Dockerfile built and pushed to your registry (replace the image below).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: avtd-runs
  labels:
    app.kubernetes.io/name: avtd-dist
spec:
  # Shared by the head and every worker pod (learners write checkpoints and the replay actor its
  # segments from whichever pod they run on): needs a storage class that provides ReadWriteMany
  # (NFS, Amazon EFS, GKE Filestore, Azure Files). Name it here if it is not the cluster's default:
  # storageClassName: efs-sc
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: avtd-paper-dmc
  labels:
    app.kubernetes.io/name: avtd-dist
spec:
  # The driver runs on the head pod; the SelectorActor serves /metrics on 0.0.0.0:9464 of the pod it is
  # placed on (inside the pod network only; nothing is exposed outside the cluster).
  entrypoint: >-
    avtd-dist train --preset paper-dmc --backend ray --device cuda --service.learner-gpus 0.2
    --service.learner-cpus 1 --service.metrics-port 9464 --service.metrics-host 0.0.0.0
    --run-dir /data/runs/paper-dmc-fish-swim-s0 --no-progress
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  backoffLimit: 0
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: registry.example.com/avtd-dist:0.1.0
          env:
            # The submitter's `ray job submit` carries the same token (authOptions covers the Ray pods).
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: avtd-ray-auth
                  key: auth_token
          resources:
            requests: {cpu: 200m, memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
  rayClusterSpec:
    rayVersion: "2.61.0"
    # Ray token authentication, set up by the operator: it puts RAY_AUTH_MODE=token and the Secret's
    # auth_token into every Ray container, and its own job-status calls carry the token. `secretName` is
    # newer than KubeRay 1.5's API (deploy/README.md, Security, says what to do with such an operator).
    authOptions:
      mode: token
      secretName: avtd-ray-auth
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        metrics-export-port: "8080"
      template:
        metadata:
          labels:
            app.kubernetes.io/name: avtd-dist
            app.kubernetes.io/component: ray-head
          annotations:
            # For a Prometheus that discovers pods by annotation (the PodMonitor is the Operator's way).
            prometheus.io/scrape: "true"
            prometheus.io/port: "9464"
            prometheus.io/path: /metrics
        spec:
          securityContext:
            fsGroup: 1000  # the image's user ray (uid 1000) writes the runs volume
          containers:
            - name: ray-head
              image: registry.example.com/avtd-dist:0.1.0
              ports:
                - {name: gcs-server, containerPort: 6379}
                - {name: dashboard, containerPort: 8265}
                - {name: client, containerPort: 10001}
                - {name: metrics, containerPort: 8080}
                - {name: avtd-metrics, containerPort: 9464}
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: runs, mountPath: /data/runs}
          volumes: &runs_volume
            - name: runs
              persistentVolumeClaim:
                claimName: avtd-runs
    workerGroupSpecs:
      - groupName: cpu
        # CPU pods. Ray places each actor wherever the resources it asks for are free: the env worker,
        # replay, evaluator and SelectorActor land here or on the head; GPU learners on the gpu group.
        replicas: 1
        minReplicas: 1
        maxReplicas: 2
        rayStartParams:
          metrics-export-port: "8080"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: avtd-dist
              app.kubernetes.io/component: ray-worker-cpu
            annotations: &scrape_annotations
              prometheus.io/scrape: "true"
              prometheus.io/port: "9464"
              prometheus.io/path: /metrics
          spec:
            securityContext:
              fsGroup: 1000
            containers:
              - name: ray-worker
                image: registry.example.com/avtd-dist:0.1.0
                ports:
                  - {name: metrics, containerPort: 8080}
                  - {name: avtd-metrics, containerPort: 9464}
                resources:
                  requests: {cpu: "8", memory: 16Gi}
                  limits: {cpu: "8", memory: 16Gi}
                volumeMounts:
                  - {name: runs, mountPath: /data/runs}
            volumes: *runs_volume
      - groupName: gpu
        # The five learners share one GPU (0.2 each).
        replicas: 1
        minReplicas: 1
        maxReplicas: 1
        rayStartParams:
          metrics-export-port: "8080"
        template:
          metadata:
            labels:
              app.kubernetes.io/name: avtd-dist
              app.kubernetes.io/component: ray-worker-gpu
            annotations: *scrape_annotations
          spec:
            securityContext:
              fsGroup: 1000
            containers:
              - name: ray-worker
                image: registry.example.com/avtd-dist:0.1.0
                ports:
                  - {name: metrics, containerPort: 8080}
                  - {name: avtd-metrics, containerPort: 9464}
                resources:
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: 1}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: 1}
                volumeMounts:
                  - {name: runs, mountPath: /data/runs}
            volumes: *runs_volume
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
