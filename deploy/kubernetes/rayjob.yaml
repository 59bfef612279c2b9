# The TADPoLe job, submitted to the RayCluster in raycluster.yaml through Ray's job server
# (KubeRay RayJob; the driver runs under Ray on the head pod, not inside a `kubectl exec`).
#
#   kubectl apply -f deploy/kubernetes/rayjob.yaml
#   kubectl logs -f job/tadpole-humanoid-stand      # the submitter follows the driver's output
#   kubectl delete rayjob tadpole-humanoid-stand    # stops the job (SIGTERM to the driver)
#
# Applying it again after a failure or a stop resumes the run: the entrypoint continues a run
# folder that holds a run.json (`tadpole run --resume`), and starts one otherwise. The same job
# from a machine outside the cluster, with Ray's token from the Secret:
#   kubectl port-forward svc/tadpole-head-svc 8265 &
#   RAY_AUTH_MODE=token RAY_AUTH_TOKEN="$(kubectl get secret tadpole -o jsonpath='{.data.auth_token}' | base64 -d)" \
#       ray job submit --address http://127.0.0.1:8265 -- tadpole run --ray auto ...
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: tadpole-humanoid-stand
spec:
  clusterSelector:
    ray.io/cluster: tadpole
  submissionMode: K8sJobMode
  # the driver gets SIGTERM on a stop and this long to stop the processes before SIGKILL
  runtimeEnvYAML: |
    env_vars:
      RAY_JOB_STOP_WAIT_TIME_S: "30"
  entrypoint: >-
    run=/runs/humanoid-stand;
    if [ -e "$run/run.json" ]; then exec tadpole run --ray auto --resume "$run" --no-progress; fi;
    exec tadpole run --ray auto --run-dir "$run" --no-progress
    --task humanoid-stand --prompt "a person standing"
    --reward-replicas 2 --actors 16 --envs-per-actor 4
    --resources reward:GPU=1 learner:GPU=1 actor:CPU=2,cpu_node=2
