#!/usr/bin/env bash
# The campaigns of docs/chance-constraints.md, in order. RUN holds the default data and models:
#   bayesmpc generate-data --out RUN && bayesmpc train --data RUN --model gp,bnn
set -euo pipefail
RUN=${1:?usage: docs/campaign/commands.sh RUN}
cd "$(dirname "$0")/../.."

# 1. calibration of gamma on seed 1000 (20 runs per candidate)
bayesmpc calibrate --run "$RUN" --config docs/campaign/calibration.toml --quiet

# 2. evaluation on seed 2 (disjoint from the calibration seed), calibrated gamma
bayesmpc campaign --run "$RUN" --runs 200 --seed 2 --quiet --name evaluation --config docs/campaign/ipopt.toml \
  --controllers smpc-gp,smpc-bnn,hybrid-gp,clairvoyant

# 3. ablation on seed 3, 50 runs, gamma = 1 (the Gaussian theory)
bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name ablation/default --config docs/campaign/ipopt.toml \
  --controllers smpc-gp,smpc-bnn,hybrid-gp,clairvoyant
for cfg in docs/campaign/ablation/*.toml; do
  name=$(basename "$cfg" .toml)
  bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name "ablation/$name" \
    --controllers smpc-gp --config "$cfg"
done

# 4. the exported data and tables of the write-up
python benchmarks/export_campaign.py --run "$RUN" --calibration --out docs/campaign/data/calibration
python benchmarks/export_campaign.py --run "$RUN" --name evaluation --out docs/campaign/data/evaluation
for f in "$RUN"/ablation/*.json; do
  name=$(basename "$f" .json)
  python benchmarks/export_campaign.py --run "$RUN" --name "ablation/$name" --out "docs/campaign/data/ablation-$name"
done

# 5. the ablation baseline with the real-time-iteration solver (the closed-loop default since)
bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name ablation/rti \
  --controllers smpc-gp,smpc-bnn --config docs/campaign/ablation-rti.toml
python benchmarks/export_campaign.py --run "$RUN" --name ablation/rti --out docs/campaign/data/ablation-rti

# 6. the exact band penalty (soft_penalty = 1e10, the default since), real-time iteration:
#    calibration on seed 1000 (hybrid-gp as its reference), evaluation on seed 2
bayesmpc calibrate --run "$RUN" --config docs/campaign/exact-penalty/calibration.toml --quiet
python benchmarks/export_campaign.py --run "$RUN" --calibration --out docs/campaign/data/exact-penalty-calibration
bayesmpc campaign --run "$RUN" --runs 200 --seed 2 --quiet --name exact-penalty/evaluation \
  --controllers smpc-gp,smpc-bnn
python benchmarks/export_campaign.py --run "$RUN" --name exact-penalty/evaluation --out docs/campaign/data/exact-penalty-evaluation


# 7. what limits the exact-penalty design: horizon, learned model or forecast? The same 50
#    runs (seed 3), gamma = 1, the learned smpc-gp against smpc-true (the stochastic MPC
#    with the true plant as its model), at N = 32 and 64, with the S_f forecast or the true
#    future S_f
bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name exact-penalty/ablation/default \
  --controllers smpc-gp,smpc-true
for cfg in docs/campaign/exact-penalty/ablation/*.toml; do
  name=$(basename "$cfg" .toml)
  bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name "exact-penalty/ablation/$name" \
    --controllers smpc-gp,smpc-true --config "$cfg"
done
for f in "$RUN"/exact-penalty/ablation/*.json; do
  name=$(basename "$f" .json)
  python benchmarks/export_campaign.py --run "$RUN" --name "exact-penalty/ablation/$name" --out "docs/campaign/data/exact-penalty-ablation-$name"
done
python benchmarks/receding_oracle.py --seed 2 --horizons 16,32,48,64 --max-runs 17

# 8. the 8-day horizon at 40 stages (coarse stages, step 7's coarse-8d) for both learned
#    stochastic MPCs, at gamma = 1, 1.5, 2 and with caution: does more back-off help?
for cfg in docs/campaign/exact-penalty/coarse/*.toml; do
  name=$(basename "$cfg" .toml)
  bayesmpc campaign --run "$RUN" --runs 50 --seed 3 --quiet --no-calibration --name "exact-penalty/coarse/$name" \
    --controllers smpc-gp,smpc-bnn --config "$cfg"
  python benchmarks/export_campaign.py --run "$RUN" --name "exact-penalty/coarse/$name" --out "docs/campaign/data/exact-penalty-coarse-$name"
done

# 9. closed-loop data aggregation for the 8-day design (bayesmpc refine; learning seeds
#    500 and 501): the refined models in "$RUN-refined", their campaigns on the hard seed 3
#    (50 runs) and on the evaluation seed 2 (200 runs), gamma = 1 (nothing calibrated)
REFINED="$RUN-refined"
bayesmpc refine --run "$RUN" --out "$REFINED" --model gp,bnn --config docs/campaign/refine/coarse-8d.toml --quiet
cp "$REFINED/refine.json" docs/campaign/data/refine.json
bayesmpc campaign --run "$REFINED" --runs 50 --seed 3 --quiet --no-calibration --name refined/ablation \
  --controllers smpc-gp,smpc-bnn --config docs/campaign/refine/coarse-8d.toml
python benchmarks/export_campaign.py --run "$REFINED" --name refined/ablation --out docs/campaign/data/refined-ablation
bayesmpc campaign --run "$REFINED" --runs 200 --seed 2 --quiet --no-calibration --name refined/evaluation \
  --controllers smpc-gp,smpc-bnn,hybrid-gp --config docs/campaign/refine/coarse-8d.toml
python benchmarks/export_campaign.py --run "$REFINED" --name refined/evaluation --out docs/campaign/data/refined-evaluation
# the refined design's reference loop (alone on the machine)
bayesmpc closed-loop --run "$REFINED" --no-calibration --controllers smpc-gp,smpc-bnn,hybrid-gp,nominal \
  --config docs/campaign/refine/coarse-8d.toml
cp "$REFINED/closed_loop.json" docs/campaign/data/refined-reference-closed-loop.json
# what the refined design's step time is made of (see docs/chance-constraints.md)
python benchmarks/bench_plan_terms.py --run "$REFINED" --config docs/campaign/refine/coarse-8d.toml \
  --out benchmarks/results/plan_terms_refined.json
python benchmarks/warm_start_check.py --run "$REFINED"
