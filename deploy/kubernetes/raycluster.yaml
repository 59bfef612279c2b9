# The TADPoLe Ray cluster on Kubernetes with KubeRay (>= 1.6, for authOptions; ray.io/v1 RayCluster).
#
#   # 1. one Secret: Ray's own token (auth_token, Ray >= 2.61 refuses to start without one)
#   #    and the reward servers' bearer token (token)
#   kubectl create secret generic tadpole --from-literal=auth_token="$(openssl rand -hex 16)" \
#       --from-literal=token="$(openssl rand -hex 16)"
#   # 2. the volumes and the cluster
#   kubectl apply -f deploy/kubernetes/raycluster.yaml
#   # 3. the weights into the model cache, once (the only step that reaches the network)
#   kubectl apply -f deploy/kubernetes/model-cache-job.yaml
#   kubectl wait --for=condition=complete job/tadpole-model-cache --timeout=2h
#   # 4. the job, submitted through Ray's job server (deploy/kubernetes/rayjob.yaml)
#   kubectl apply -f deploy/kubernetes/rayjob.yaml
#   kubectl logs -f job/tadpole-humanoid-stand   # the driver's output, through Ray
#   # more actors while it runs (the autoscaler adds actor pods for them)
#   kubectl exec "$(kubectl get pod -l ray.io/cluster=tadpole,ray.io/node-type=head -o name)" \
#       -- tadpole scale /runs/humanoid-stand --actors 32
#
# Node types: the head runs Ray's services, the job's driver and its registry (num-cpus 0:
# no process of the job lands there by accident); the `gpu` group holds one GPU per pod, for
# the reward replicas and the learner (reward:GPU=1 learner:GPU=1); the `actors` group runs the
# actors (8 CPUs and the custom resource cpu_node=8 per pod: 4 actors at actor:CPU=2,cpu_node=2).
# The job's 2 replicas, learner and 16 actors fit the minimum size; the autoscaler grows the
# actor group to 8 pods, 32 actors, for `tadpole scale --actors 32`, and shrinks it when idle.
#
# Volumes: the run folder (`runs`, ReadWriteMany: NFS, CephFS, EFS, Filestore...) is mounted at
# /runs on every pod, since every process writes there: the driver its run.json and progress,
# the learner checkpoints and the episode log, the actors their logs and evaluation videos.
# The Hugging Face cache (`hf-cache`) is filled once by model-cache-job.yaml and mounted
# read-only at /hf on the GPU pods, where the reward servers load the weights offline.
#
# Images: the project's (docker/), built with the Ray extra; each pins Ray 2.61.0 (the RayCluster's
# rayVersion) and starts from the same Python (3.11.13), as Ray requires of every node:
#   docker build -f docker/server.Dockerfile --build-arg EXTRAS=server,learn,ray -t tadpole-server:0.1.0 .
#   docker build -f docker/actor.Dockerfile --build-arg EXTRAS=sim,ray -t tadpole-actor:0.1.0 .
# KubeRay starts Ray in each container (it replaces the images' entrypoint with `ray start`),
# puts RAY_AUTH_MODE=token and the Secret's auth_token in every Ray container (authOptions),
# the autoscaler's and the job submitter's included.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tadpole-runs
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tadpole-hf-cache
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: tadpole
spec:
  rayVersion: "2.61.0"
  authOptions:
    mode: token
    secretName: tadpole
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    resources:
      limits:
        cpu: 500m
        memory: 512Mi
      requests:
        cpu: 500m
        memory: 512Mi
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        containers:
          - name: ray-head
            image: tadpole-server:0.1.0
            env:
              - name: TADPOLE_TOKEN
                valueFrom:
                  secretKeyRef:
                    name: tadpole
                    key: token
              - name: HF_HUB_OFFLINE
                value: "1"
            ports:
              - containerPort: 6379
                name: gcs
              - containerPort: 8265
                name: dashboard
              - containerPort: 10001
                name: client
            resources:
              limits:
                cpu: "4"
                memory: 16Gi
              requests:
                cpu: "4"
                memory: 16Gi
            volumeMounts:
              - name: runs
                mountPath: /runs
        volumes:
          - name: runs
            persistentVolumeClaim:
              claimName: tadpole-runs
  workerGroupSpecs:
    - groupName: gpu
      replicas: 3
      minReplicas: 3
      maxReplicas: 4
      rayStartParams:
        num-cpus: "8"
        num-gpus: "1"
      template:
        spec:
          containers:
            - name: ray-worker
              image: tadpole-server:0.1.0
              env:
                - name: TADPOLE_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: tadpole
                      key: token
                - name: HF_HUB_OFFLINE
                  value: "1"
              resources:
                limits:
                  cpu: "8"
                  memory: 48Gi
                  nvidia.com/gpu: "1"
                requests:
                  cpu: "8"
                  memory: 48Gi
                  nvidia.com/gpu: "1"
              volumeMounts:
                - name: runs
                  mountPath: /runs
                - name: hf-cache
                  mountPath: /hf
                  readOnly: true
          volumes:
            - name: runs
              persistentVolumeClaim:
                claimName: tadpole-runs
            - name: hf-cache
              persistentVolumeClaim:
                claimName: tadpole-hf-cache
                readOnly: true
    - groupName: actors
      replicas: 4
      minReplicas: 4
      maxReplicas: 8
      rayStartParams:
        num-cpus: "8"
        resources: '"{\"cpu_node\": 8}"'
      template:
        spec:
          containers:
            - name: ray-worker
              image: tadpole-actor:0.1.0
              env:
                - name: TADPOLE_TOKEN
                  valueFrom:
                    secretKeyRef:
                      name: tadpole
                      key: token
                - name: MUJOCO_GL
                  value: egl
              resources:
                limits:
                  cpu: "8"
                  memory: 16Gi
                requests:
                  cpu: "8"
                  memory: 16Gi
              volumeMounts:
                - name: runs
                  mountPath: /runs
          volumes:
            - name: runs
              persistentVolumeClaim:
                claimName: tadpole-runs
