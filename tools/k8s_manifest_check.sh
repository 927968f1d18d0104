#!/usr/bin/env bash
# Validates docs/bake-k8s-indexed-job.yaml against the Kubernetes API schema, offline.
#
#   tools/k8s_manifest_check.sh
#
# kubernetes-validate (PyPI) ships the OpenAPI schemas of Kubernetes 1.25 to 1.37; it is
# installed in a virtual environment under target/ (K8S_CHECK_VENV to put it elsewhere). The
# manifest must pass --strict (no unknown fields) against the oldest and the newest schema it
# ships. The schema sees field names, types and required fields, not the values the API server
# checks (an enum such as completionMode or restartPolicy, a missing image), so the script also
# checks those the bake depends on: an Indexed Job whose PERSONA_GESTOR_SHARDS is its
# completions. And a misspelt copy must fail, so the check is known to be able to.
# (kubectl --dry-run=client needs an API server to fetch the schema from; none here.)
set -euo pipefail
cd "$(dirname "$0")/.."
manifest=docs/bake-k8s-indexed-job.yaml
venv=${K8S_CHECK_VENV:-target/k8s-validate-venv}
if ! "$venv/bin/kubernetes-validate" --version 2>/dev/null | grep -qx 1.37.0; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check kubernetes-validate==1.37.0
fi
for version in 1.25 1.37; do
  "$venv/bin/kubernetes-validate" --strict --quiet -k "$version" "$manifest"
done
"$venv/bin/python" - "$manifest" <<'EOF'
import sys, yaml
job = yaml.safe_load(open(sys.argv[1]))
assert (job["apiVersion"], job["kind"]) == ("batch/v1", "Job"), "not a batch/v1 Job"
spec, pod = job["spec"], job["spec"]["template"]["spec"]
assert spec.get("completionMode") == "Indexed", "completionMode must be Indexed (JOB_COMPLETION_INDEX)"
assert pod.get("restartPolicy") in ("Never", "OnFailure"), "a Job's pods restart Never or OnFailure"
(bake,) = [c for c in pod["containers"] if c["command"][:2] == ["persona-gestor", "bake"]]
assert bake.get("image"), "the bake container has no image"
env = {e["name"]: e.get("value") for e in bake.get("env", [])}
shards = env.get("PERSONA_GESTOR_SHARDS")
assert shards == str(spec["completions"]), f"PERSONA_GESTOR_SHARDS={shards} but completions={spec['completions']}"
mounts = {m["name"] for m in bake.get("volumeMounts", [])}
assert mounts <= {v["name"] for v in pod.get("volumes", [])}, "a volume mount names no volume"
EOF
bad=$(mktemp)
trap 'rm -f "$bad"' EXIT
sed 's/parallelism:/parallelsim:/' "$manifest" >"$bad"
if "$venv/bin/kubernetes-validate" --strict --quiet "$bad" >/dev/null 2>&1; then
  echo "k8s_manifest_check: a misspelt field passed the validator" >&2
  exit 1
fi
echo "k8s_manifest_check: $manifest is a valid Kubernetes 1.25-1.37 Indexed Job ($(grep -m1 'completions:' "$manifest" | awk '{print $2}') shards)"
