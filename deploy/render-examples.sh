#!/usr/bin/env bash
# Regenerate the example router configs in deploy/ (tests/deploy checks they match the renderer).
set -euo pipefail
cd "$(dirname "$0")/.."
P="${PICKCELL:-.venv/bin/pickcell}"
C=/etc/pickcell/tls
"$P" deploy router-config --cell cell-1 --certs $C --listen tls/0.0.0.0:7447 >deploy/router.cell-1.json5
for cell in cell-1 cell-2; do
    "$P" deploy router-config --cell $cell --certs $C --listen tls/0.0.0.0:7447 \
        --connect tls/plant-router:7447 >deploy/topology/$cell.json5
done
"$P" deploy plant-config --cell cell-1 --cell cell-2 --certs $C --listen tls/0.0.0.0:7447 >deploy/topology/plant.json5
