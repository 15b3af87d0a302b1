# Overlay of compose.yaml: the policy server accepts only adapters signed by a trusted key.
#
#   TRUST_DIR=/path/to/trusted-keys SIGNING_KEY=/path/to/alice.key \
#     docker compose -f docker/compose.yaml -f docker/compose.trust.yaml up
#
# TRUST_DIR is a directory of public keys (*.pub, from `policylib keys generate`); a select
# or push of an adapter without a valid signature by one of them is refused
# (untrusted_adapter). The shipped library is signed with the DEMO key only, which no
# deployment trusts: the one-shot `trust-init` (`policylib library sign`) signs every task
# of the library in the store with SIGNING_KEY (a private key whose .pub is in TRUST_DIR,
# readable by uid 1000) before the server starts, so START_TASK and the plan's tasks serve. A SIGNING_KEY that is not in
# TRUST_DIR stops trust-init with one error line, and the server does not start. See
# docker/README.md.

services:
  trust-init:
    image: policylib:robot
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: robot
    init: true
    entrypoint: ["policylib"]
    command: ["library", "sign", "--store", "/data/store", "--key", "/keys/signing.key", "--trust", "/trust"]
    volumes:
      - store:/data
      - type: bind
        source: ${SIGNING_KEY:?set SIGNING_KEY to the private key (NAME.key) whose public key is in TRUST_DIR}
        target: /keys/signing.key
        read_only: true
      - type: bind
        source: ${TRUST_DIR:?set TRUST_DIR to a directory of trusted public keys (*.pub)}
        target: /trust
        read_only: true
    depends_on:
      store-init:
        condition: service_completed_successfully
    restart: "no"

  policy-server:
    command: ["serve", "--zenoh-config", "/certs/server.json5", "--robot", "${ROBOT:-robot0}",
              "--store", "/data/store", "--task", "${START_TASK:-window-open-v3}", "--metrics-port", "9464",
              "--trust", "/trust"]
    volumes:
      - type: bind
        source: ${TRUST_DIR:?set TRUST_DIR to a directory of trusted public keys (*.pub)}
        target: /trust
        read_only: true
    depends_on:
      trust-init:
        condition: service_completed_successfully
