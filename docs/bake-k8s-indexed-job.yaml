# Bake a dialogue script on Kubernetes: an Indexed Job runs one pod per shard; every pod bakes
# its own balanced share of the lines into the shared volume and writes its shard manifest.
# When the Job is complete, join the shards in a pod that mounts the same volume:
#   kubectl run bake-merge --rm -i --restart=Never --image=$IMAGE --overrides='{"spec": {
#     "containers": [{"name": "bake-merge", "image": "'"$IMAGE"'",
#       "command": ["persona-gestor", "bake", "--merge", "--out", "/bake/out"],
#       "volumeMounts": [{"name": "bake", "mountPath": "/bake"}]}],
#     "volumes": [{"name": "bake", "persistentVolumeClaim": {"claimName": "dialogue-bake"}}]}}'
# The image holds the persona-gestor binary (cargo build --release) and the checkpoint; the
# volume holds the input lines and receives the output (pods on several nodes write to it:
# the claim needs ReadWriteMany). CI validates this file against the Kubernetes 1.25-1.37 API
# schemas (tools/k8s_manifest_check.sh); it has not run on a cluster.
apiVersion: batch/v1
kind: Job
metadata:
  name: persona-gestor-bake
spec:
  completionMode: Indexed
  completions: 8          # shards
  parallelism: 8
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: bake
          image: registry.example.com/persona-gestor:latest
          command: ["persona-gestor", "bake", "/bake/lines", "--out", "/bake/out",
                    "--checkpoint", "/models/persona_gestor_demo.safetensors", "--asset-root", "/bake"]
          env:
            # JOB_COMPLETION_INDEX is set by Kubernetes; the shard count is the Job's completions.
            - name: PERSONA_GESTOR_SHARDS
              value: "8"
          resources:
            requests: { cpu: "2", memory: "2Gi" }
          volumeMounts:
            - { name: bake, mountPath: /bake }
      volumes:
        - name: bake
          persistentVolumeClaim: { claimName: dialogue-bake }
