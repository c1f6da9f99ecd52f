#!/usr/bin/env bash
# The bridge's cost and its telemetry latency, on this machine: two realtime instances
# (plant + tribod each, 1 kHz, telemetry at 100 Hz), one tribo-bridge serving both, and a
# remote reader on loopback, beside a local reader of the same feed. Prints the bridge's CPU
# use over the run and the latency of telemetry samples from the loop's send to each reader
# (median, p99, max).
#
#   cargo build --release --workspace && tools/bridge/measure.sh [SECONDS]
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=target/release
seconds=${1:-30}
dir=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null; wait 2>/dev/null; rm -rf "$dir"' EXIT
tag="measure-$$"
for i in a b; do
    printf '[ipc]\ninstance = "%s-%s"\n[run]\nduration_s = 3600.0\nmode = "realtime"\n' "$tag" "$i" > "$dir/plant-$i.toml"
    printf '[ipc]\ninstance = "%s-%s"\n[loop]\nmode = "realtime"\nmax_sensor_age_ms = 50\n[telemetry]\nrate_hz = 100.0\n' "$tag" "$i" > "$dir/daemon-$i.toml"
    "$bin/tribo-plant" "$dir/plant-$i.toml" > "$dir/plant-$i.log" 2>&1 &
    "$bin/tribod" "$dir/daemon-$i.toml" > "$dir/daemon-$i.log" 2>&1 &
done
port=$((20000 + $$ % 20000))
cat > "$dir/bridge.toml" <<TOML
[bridge]
rig = "measure"
instances = ["$tag-a", "$tag-b"]
[zenoh]
listen = ["tcp/127.0.0.1:$port"]
[metrics]
listen = ""
TOML
sleep 2
"$bin/tribo-bridge" "$dir/bridge.toml" > "$dir/bridge.log" 2>&1 &
bridge=$!
sleep 3
ticks_per_s=$(getconf CLK_TCK)
cpu() { awk '{print $14 + $15}' "/proc/$bridge/stat"; }
start=$(cpu)
# The same samples, read side by side: on this machine from the instance's own feed
# (iceoryx2: the writer's decimation and poll alone), and through the bridge over zenoh.
"$bin/triboctl" --instance "$tag-a" watch telemetry --latency --duration "$seconds" \
    > "$dir/local.txt" 2> "$dir/local.log" &
local_reader=$!
"$bin/triboctl" --remote "tcp/127.0.0.1:$port" --rig measure --instance "$tag-a" \
    watch telemetry --latency --duration "$seconds" > "$dir/remote.txt" 2> "$dir/remote.log"
end=$(cpu)
wait "$local_reader"
echo "local (iceoryx2 feed):  $(cat "$dir/local.txt")"
echo "remote (zenoh, bridge): $(cat "$dir/remote.txt")"
awk -v d="$((end - start))" -v hz="$ticks_per_s" -v s="$seconds" \
    'BEGIN { printf "tribo-bridge CPU over %d s, two instances at 100 Hz: %.2f %% of one core\n", s, 100 * d / hz / s }'
