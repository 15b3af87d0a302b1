# policylib on one Docker host, with mutual TLS and access control: a Zenoh router, the
# policy server (a Zenoh client of the router), a robot controller, the supervisor running a
# task plan, and (opt-in, profile `train`) a trainer that fine-tunes an adapter and pushes it.
#
#   docker compose -f docker/compose.yaml up --build              # certs, store, router, server, controller, supervisor
#   docker compose -f docker/compose.yaml --profile train up trainer
#   docker compose -f docker/compose.yaml run --rm supervisor status --zenoh-config /certs/supervisor.json5
#
# Needs Docker Compose v2 and Docker Engine 26 or later (volume `subpath` mounts). The
# one-shot `certs-init` writes a CA and one certificate and Zenoh config per role into the
# `certs` volume; the router listens on TLS only, with mTLS (no certificate from that CA, no
# connection) and an ACL that allows each role only its key expressions (default deny).
# Each service mounts only its role's files, read-only, at /certs. The router's port is
# published on 127.0.0.1 unless PUBLISH_ADDR says otherwise. See docker/README.md and
# docs/security.md.

name: policylib

x-robot-image: &robot-image
  # the serving side, built from the robot install (no torch, SB3, gymnasium or Meta-World)
  image: policylib:robot
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: robot
  # Docker's init as PID 1 (forwards SIGTERM, reaps children); the image has no init of its own
  init: true

x-full-image: &full-image
  # everything, training and Meta-World included
  image: policylib:cpu
  build:
    context: ..
    dockerfile: docker/Dockerfile
    target: full
  init: true

services:
  # One-shot: the deployment's PKI (policylib.serve.secure.init_secure) and one bundle per
  # service in the certs volume (<bundle>/: ca.pem, the role's certificate, key and Zenoh
  # config naming them under /certs). Idempotent: an existing PKI is kept (another ROBOT or
  # TLS_HOSTS is refused: remove the certs volume to issue new certificates). The CA key
  # stays in /pki/pki, which no other service mounts.
  certs-init:
    <<: *robot-image
    entrypoint: ["python", "-c"]
    command:
      - |
        import json, os, sys
        from pathlib import Path
        from cryptography import x509
        from cryptography.x509.oid import NameOID
        from policylib.serve.secure import ROLES, SERVER, client_zenoh_config, common_name, init_secure, server_zenoh_config
        root = Path(os.environ.get("CERTS_DIR", "/pki"))
        mount = os.environ.get("CERTS_MOUNT")  # where the services see their bundle (default: the bundle dir)
        robot = os.environ.get("ROBOT", "robot0")
        hosts = [h.strip() for h in os.environ.get("TLS_HOSTS", "router,127.0.0.1,localhost").split(",") if h.strip()]
        listen, connect = ["tls/0.0.0.0:7447"], ["tls/router:7447"]
        pki = root / "pki"
        if (pki / "ca.pem").exists():
            cert = x509.load_pem_x509_certificate((pki / f"{SERVER}.pem").read_bytes())
            cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
            san = [str(n.value) for n in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value]
            if cn != common_name(robot, SERVER):
                sys.exit(f"the certs volume holds certificates for {cn.rsplit('-', 1)[0]!r}, not ROBOT={robot!r}; remove the certs volume to issue new ones")
            if sorted(san) != sorted(hosts):
                sys.exit(f"the server certificate is valid for {','.join(san)}, not TLS_HOSTS={','.join(hosts)}; remove the certs volume to issue new ones (a new CA)")
            print(f"keeping the PKI in {pki}")
        else:
            init_secure(pki, robot, ROLES, hosts, listen=listen, connect=connect)
            print(f"wrote a CA and certificates for robot {robot} ({', '.join(hosts)}) to {pki}")
        def write(path, data, mode):
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
            try:
                os.fchmod(fd, mode)
                os.write(fd, data)
            finally:
                os.close(fd)
        def bundle(name, cert_name, conf):
            out = root / name
            out.mkdir(mode=0o755, exist_ok=True)
            ref = Path(mount) if mount else out.resolve()
            for src in ("ca.pem", f"{cert_name}.pem", f"{cert_name}.key"):
                write(out / src, (pki / src).read_bytes(), 0o600 if src.endswith(".key") else 0o644)
            paths = (str(ref / "ca.pem"), str(ref / f"{cert_name}.pem"), str(ref / f"{cert_name}.key"))
            text = f"// Zenoh config of the {name} of robot {robot!r}, written by certs-init (docker/compose.yaml).\n"
            write(out / f"{name}.json5", (text + json.dumps(conf(*paths), indent=2) + "\n").encode(), 0o644)
        # the router: the TLS listener with mTLS and the ACL, in router mode
        bundle("router", SERVER, lambda *p: {**server_zenoh_config(robot, ROLES, listen, *p), "mode": "router"})
        # the policy server: a client of the router with the server's certificate
        bundle(SERVER, SERVER, lambda *p: client_zenoh_config(connect, *p))
        for role in ROLES:
            bundle(role, role, lambda *p: client_zenoh_config(connect, *p))
        print("bundles:", " ".join(sorted(p.name for p in root.iterdir() if p.name != "pki")))
    environment:
      CERTS_DIR: /pki
      CERTS_MOUNT: /certs
      ROBOT: ${ROBOT:-robot0}
      # names and addresses clients reach the router by (the server certificate's SANs)
      TLS_HOSTS: ${TLS_HOSTS:-router,127.0.0.1,localhost}
    volumes:
      - certs:/pki
    restart: "no"

  router:
    # keep it on the same 1.x line as the eclipse-zenoh Python package
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    # zenohd as PID 1 would ignore SIGTERM: Docker's init forwards it
    init: true
    command: ["-c", "/certs/router.json5", "--no-multicast-scouting"]
    volumes:
      - type: volume
        source: certs
        target: /certs
        read_only: true
        volume:
          subpath: router
    ports:
      # host tools connect through tls/127.0.0.1:7447; set PUBLISH_ADDR (and TLS_HOSTS) to reach it from other machines
      - "${PUBLISH_ADDR:-127.0.0.1}:7447:7447"
    # healthy once zenohd listens on 7447 (a LISTEN socket in /proc/net/tcp: no connection, no log noise)
    healthcheck:
      test: ["CMD", "grep", "-q", ":1D17 00000000:0000 0A", "/proc/net/tcp"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s
    depends_on:
      certs-init:
        condition: service_completed_successfully
    restart: unless-stopped

  # One-shot: fill the store volume on first start (policylib.library.seed.seed_store: the
  # shipped library, or a clearly labelled PLACEHOLDER library of random adapters if none
  # is shipped, which needs the full image), and export the base as /data/base.safetensors
  # for the trainer.
  store-init:
    <<: *robot-image
    entrypoint: ["python", "-c"]
    command:
      - |
        import shutil
        from pathlib import Path
        from adapters_store import Store
        from policylib.library import LIBRARY_DIR, listing_path
        from policylib.library.seed import seed_store
        from policylib.serve.runtime import find_base
        store = Store("/data/store")
        if not store.list_objects(kind="base"):
            lib = LIBRARY_DIR
            if not listing_path(lib).is_file():
                from policylib.library.placeholder import build_placeholder_library
                print("no shipped library: building a PLACEHOLDER library (random, untrained adapters)")
                lib = Path("/data/placeholder")
                build_placeholder_library(lib)
            print(f"seeded {seed_store(store, lib)} tasks from {lib}")
        shutil.copyfile(store.path(find_base(store)), "/data/base.safetensors")
        print("tasks:", " ".join(sorted(store.refs())))
    environment:
      POLICYLIB_STORE: /data/store
    volumes:
      - store:/data
    restart: "no"

  policy-server:
    <<: *robot-image
    command: ["serve", "--zenoh-config", "/certs/server.json5", "--robot", "${ROBOT:-robot0}",
              "--store", "/data/store", "--task", "${START_TASK:-window-open-v3}"]
    environment:
      POLICYLIB_STORE: /data/store
    volumes:
      - store:/data
      - type: volume
        source: certs
        target: /certs
        read_only: true
        volume:
          subpath: server
    depends_on:
      router:
        condition: service_healthy
      store-init:
        condition: service_completed_successfully
    # SIGTERM -> clean shutdown; the active task is restored from /data/store/runtime/ on restart
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped
    # healthy once the server answers status through the router (with its own certificate)
    healthcheck:
      test: ["CMD", "policylib-supervisor", "status", "--zenoh-config", "/certs/server.json5",
             "--robot", "${ROBOT:-robot0}", "--timeout", "3"]
      interval: 10s
      timeout: 10s
      retries: 6
      start_period: 20s

  controller:
    <<: *full-image
    # follows whatever task is active; reports each episode on policylib/<robot>/events/controller
    entrypoint: ["python", "/app/examples/robot_controller.py"]
    command: ["--zenoh-config", "/certs/controller.json5", "--robot", "${ROBOT:-robot0}",
              "--episodes", "${EPISODES:-1000}", "--timeout", "120"]
    volumes:
      - type: volume
        source: certs
        target: /certs
        read_only: true
        volume:
          subpath: controller
    depends_on:
      policy-server:
        condition: service_healthy
    restart: on-failure

  supervisor:
    <<: *robot-image
    entrypoint: ["policylib-supervisor"]
    command: ["run", "/app/examples/plan.yaml", "--zenoh-config", "/certs/supervisor.json5",
              "--robot", "${ROBOT:-robot0}"]
    volumes:
      - type: volume
        source: certs
        target: /certs
        read_only: true
        volume:
          subpath: supervisor
    depends_on:
      policy-server:
        condition: service_healthy
      controller:
        condition: service_started
    restart: "no"

  # Fine-tune TRAIN_TASK and push the adapter. Starting it again resumes an interrupted run
  # (--resume when /runs/<task> holds a checkpoint) and only pushes a finished one. A private
  # key mounted at /keys/signing.key signs the push (needed when the server has --trust).
  trainer:
    <<: *full-image
    profiles: ["train"]
    entrypoint: ["sh", "-c"]
    command:
      - |
        set -e
        out="/runs/$${TRAIN_TASK}"
        state=$$(python -c 'import sys; from policylib.train.rundir import RunDir; r = RunDir(sys.argv[1]); print("finished" if r.is_finished() else "resume" if r.is_resumable() else "new")' "$$out")
        echo "trainer: run $$out is $$state"
        if [ "$$state" != finished ]; then
          resume=""
          if [ "$$state" = resume ]; then resume="--resume"; fi
          policylib finetune --base /data/base.safetensors --task "$${TRAIN_TASK}" --mode lora \
            --rank "$${RANK}" --max-timesteps "$${TIMESTEPS}" --out "$$out" $$resume
        fi
        sign=""
        if [ -f /keys/signing.key ]; then sign="--sign-key /keys/signing.key"; fi
        policylib push "$$out/adapter.actor.safetensors" --task "$${TRAIN_TASK}" --robot "$${ROBOT}" \
          --zenoh-config /certs/trainer.json5 $$sign
    environment:
      POLICYLIB_STORE: /data/store
      ROBOT: ${ROBOT:-robot0}
      TRAIN_TASK: ${TRAIN_TASK:-drawer-open-v3}
      RANK: ${RANK:-8}
      TIMESTEPS: ${TIMESTEPS:-2000000}
    volumes:
      - store:/data:ro
      - runs:/runs
      - type: volume
        source: certs
        target: /certs
        read_only: true
        volume:
          subpath: trainer
    depends_on:
      policy-server:
        condition: service_healthy
    restart: "no"

volumes:
  store:
  runs:
  certs:
