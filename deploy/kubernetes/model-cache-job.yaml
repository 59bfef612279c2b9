# Fills the Hugging Face cache volume (tadpole-hf-cache, from raycluster.yaml) with the model
# weights, once, before the first job: the reward servers load them offline from /hf.
#
#   kubectl apply -f deploy/kubernetes/model-cache-job.yaml
#   kubectl wait --for=condition=complete job/tadpole-model-cache --timeout=2h
#
# MODELS lists the Hugging Face repositories to fetch (the README's `hf download` lines): the
# image model by default; add the video models for Video-TADPoLe. A gated model needs a token:
# add HF_TOKEN from a Secret of your own. Running it again fetches only what is missing.
apiVersion: batch/v1
kind: Job
metadata:
  name: tadpole-model-cache
spec:
  backoffLimit: 3
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: fetch
          image: tadpole-server:0.1.0
          command: ["sh", "-c", "for m in $MODELS; do hf download \"$m\" >/dev/null || exit 1; echo \"cached $m\"; done"]
          env:
            - name: MODELS
              value: stabilityai/stable-diffusion-2-1-base
            # the image says offline (its servers never reach the network); this job must not
            - name: HF_HUB_OFFLINE
              value: "0"
            - name: HF_HOME
              value: /hf
          resources:
            limits:
              cpu: "2"
              memory: 4Gi
            requests:
              cpu: "2"
              memory: 4Gi
          volumeMounts:
            - name: hf-cache
              mountPath: /hf
      volumes:
        - name: hf-cache
          persistentVolumeClaim:
            claimName: tadpole-hf-cache
