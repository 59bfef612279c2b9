# The TADPoLe job on Kubernetes with KubeRay (ray.io/v1 RayCluster).
#
#   kubectl create secret generic tadpole --from-literal=token="$(openssl rand -hex 16)"
#   kubectl apply -f deploy/kubernetes/raycluster.yaml
#   kubectl exec -it "$(kubectl get pod -l ray.io/cluster=tadpole,ray.io/node-type=head -o name)" \
#       -- tadpole run --ray auto --task humanoid-stand --prompt "a person standing" \
#       --actors 16 --envs-per-actor 4 --run-dir /runs/humanoid-stand \
#       --resources reward:GPU=0.5,gpu_node=1 learner:GPU=0.5,gpu_node=1 actor:CPU=2,cpu_node=2
#
# The head pod is the GPU node: Ray's head, the reward replica(s) and the learner (custom
# resource gpu_node); the worker group runs the actors (cpu_node). The run folder is a
# persistent volume mounted on the head at /runs, where the driver and the learner write it
# (actors only send episodes over gRPC); the Hugging Face cache with the weights is mounted
# read-only at /hf. KubeRay starts Ray in each container (it replaces the images' entrypoint
# with `ray start`). The images are the project's (docker/): server.Dockerfile and
# actor.Dockerfile, built with the Ray extra:
#   docker build -f docker/server.Dockerfile --build-arg EXTRAS=server,learn,ray -t tadpole-server:0.1.0 .
#   docker build -f docker/actor.Dockerfile --build-arg EXTRAS=sim,ray -t tadpole-actor:0.1.0 .
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tadpole-runs
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tadpole-hf-cache
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: tadpole
spec:
  rayVersion: "2.60.0"
  headGroupSpec:
    rayStartParams:
      num-cpus: "8"
      resources: '"{\"gpu_node\": 4}"'
      include-dashboard: "false"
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
              - containerPort: 10001
                name: client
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
  workerGroupSpecs:
    - groupName: actors
      replicas: 4
      minReplicas: 1
      maxReplicas: 32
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
