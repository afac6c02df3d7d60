#!/usr/bin/env bash
# A client generated from the OpenAPI document by a standard generator type-checks against it:
# openapi-typescript turns api/openapi.json (or the document given as $1) into TypeScript types, and tsc --strict
# compiles scripts/generated_client/usage.ts, a small client written against them (fetch a job, read its status,
# progress, times, outputs and budget; a job list page; a claim; the error body). Exit 0: it compiles; else tsc's
# errors name what the document got wrong. The two tools (pinned in scripts/generated_client/package.json and its
# lock) are installed once from npm into out/generated-client/tools (HAIRLOOK_CLIENT_CHECK_DIR moves it).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
DOC="$(realpath "${1:-$ROOT/api/openapi.json}")"
WORK="${HAIRLOOK_CLIENT_CHECK_DIR:-$ROOT/out/generated-client}"
TOOLS="$WORK/tools"
SRC="$ROOT/scripts/generated_client"

mkdir -p "$TOOLS"
if ! cmp -s "$SRC/package-lock.json" "$TOOLS/package-lock.json" || [ ! -x "$TOOLS/node_modules/.bin/tsc" ]; then
    cp "$SRC/package.json" "$SRC/package-lock.json" "$TOOLS/"
    npm ci --prefix "$TOOLS" --no-audit --no-fund --loglevel=error >&2
fi
CASE="$(mktemp -d "$WORK/case.XXXXXX")"
trap 'rm -rf "$CASE"' EXIT
"$TOOLS/node_modules/.bin/openapi-typescript" "$DOC" --output "$CASE/openapi.d.ts" >/dev/null
cp "$SRC/usage.ts" "$CASE/usage.ts"
"$TOOLS/node_modules/.bin/tsc" --noEmit --strict --noUnusedLocals false --target es2022 --lib es2022,dom \
    --module es2022 --moduleResolution bundler "$CASE/usage.ts"
echo "a client generated from $(basename "$DOC") by openapi-typescript type-checks (tsc --strict)"
