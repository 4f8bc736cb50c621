# shellcheck shell=bash
# The access control of a secure Zenoh router of SACPlanner Edge, shared by make-credentials.sh
# (clients identified by user name) and make-certs.sh (identified by their certificate's
# common name). Sourced, not run.
#
#   acl_robots N | ID...                   the array robots: r1..rN or the ids, checked
#   acl_check_robot_ids ID...              exit 2 with the reason for an unusable robot id
#   acl_check_prefix PREFIX                exit 2 for a prefix that is no key expression
#   acl_print SUBJECT_FIELD PREFIX ID...   the `access_control: {...}` block, default deny
#
# SUBJECT_FIELD is "usernames" or "cert_common_names": each robot's subject is its id, each
# service's its name, under that field. PREFIX is the deployment's key prefix
# (SACP_KEY_PREFIX, "sacp" by default): every key expression starts with it.
#
# Rules are checked at the router, on each client's link: "ingress" is what a client sends,
# "egress" what the router delivers to it. A rule's key expression must INCLUDE the message's.
# Zenoh 1.10 reads access control once at start-up: restart the router after a change.

ACL_SERVICES=(costmap waypoint inference worker)
ACL_RESERVED=(costmap waypoint inference worker ops router sim robots services health)

acl_robots() { # N | ROBOT_ID... -> the array robots (r1..rN, or the ids), checked
  robots=()
  if [ $# -eq 1 ] && [[ "$1" =~ ^[0-9]+$ ]]; then
    [ "$1" -ge 1 ] || { echo "error: need at least one robot" >&2; exit 2; }
    for i in $(seq 1 "$1"); do robots+=("r$i"); done
  else
    robots=("$@")
  fi
  acl_check_robot_ids "${robots[@]}"
}

acl_check_robot_ids() {
  local id name
  for id in "$@"; do
    # The robot id is a Zenoh key chunk (common/keys.py ROBOT_ID_PATTERN) and a subject.
    [[ "$id" =~ ^[A-Za-z0-9_-]{1,64}$ ]] || { echo "error: invalid robot id '$id'" >&2; exit 2; }
    for name in "${ACL_RESERVED[@]}"; do
      [ "$id" != "$name" ] || { echo "error: '$id' is reserved for a service" >&2; exit 2; }
    done
    [[ "$id" != sim-* ]] || { echo "error: ids sim-* belong to the sim fleet" >&2; exit 2; }
  done
  if [ "$(printf '%s\n' "$@" | sort | uniq -d)" != "" ]; then
    echo "error: duplicate robot id" >&2
    exit 2
  fi
}

acl_check_prefix() {
  # One or more key chunks: what common/keys.py accepts as a prefix.
  [[ "$1" =~ ^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$ ]] || {
    echo "error: invalid key prefix '$1'" >&2
    exit 2
  }
}

_acl_list() { local sep="" s; printf '['; for s in "$@"; do printf '%s"%s"' "$sep" "$s"; sep=", "; done; printf ']'; }

_acl_rule() { # id flows-csv messages-csv key...
  local id="$1" flows="$2" messages="$3"
  shift 3
  # shellcheck disable=SC2086  # the csv lists split on purpose (the caller turned globbing off)
  printf '      { id: "%s", permission: "allow", flows: %s, messages: %s,\n        key_exprs: %s },\n' \
    "$id" "$(_acl_list ${flows//,/ })" "$(_acl_list ${messages//,/ })" "$(_acl_list "$@")"
}

_acl_robot_rules() { # prefix rule-prefix robot-key-chunk
  local k="$1" p="$2" r="$3"
  _acl_rule "$p-publish" ingress put "$k/robot/$r/scan" "$k/robot/$r/odom" \
    "$k/robot/$r/status" "$k/robot/$r/goal" "$k/robot/$r/planner" "$k/robot/$r/cancel"
  _acl_rule "$p-token" ingress liveliness_token "$k/alive/robot/$r"
  # Its own goal key too: an operator's goal (sacplanner goal, the dashboard) comes on it.
  _acl_rule "$p-command-subscribe" ingress declare_subscriber "$k/robot/$r/cmd_vel" \
    "$k/robot/$r/refusal" "$k/robot/$r/goal_result" "$k/robot/$r/cancel" "$k/robot/$r/goal"
  _acl_rule "$p-command-receive" egress put "$k/robot/$r/cmd_vel" "$k/robot/$r/refusal" \
    "$k/robot/$r/goal_result" "$k/robot/$r/cancel" "$k/robot/$r/goal"
}

_acl_service_rules() { # prefix name "subscribed topics" "published topics"
  local k="$1" s="$2" sub=() pub=() t
  for t in $3; do sub+=("$k/robot/*/$t"); done
  for t in $4; do pub+=("$k/robot/*/$t"); done
  _acl_rule "$s-subscribe" ingress declare_subscriber "${sub[@]}"
  _acl_rule "$s-receive" egress put "${sub[@]}"
  _acl_rule "$s-publish" ingress put "${pub[@]}"
  _acl_rule "$s-see-subscribers" egress declare_subscriber "${pub[@]}"
  _acl_rule "$s-token" ingress liveliness_token "$k/alive/service/$s/*"
  _acl_rule "$s-health-queryable" ingress declare_queryable "$k/service/$s/*/health"
  _acl_rule "$s-health-answer" ingress reply "$k/service/$s/*/health"
}

acl_print() { # subject-field prefix robot-id...
  local field="$1" k="$2" r s u
  shift 2
  local robots=("$@")
  cat <<EOF
  access_control: {
    enabled: true,
    default_permission: "deny",
    rules: [
      // Robot rN: put its own sensor topics, hold its own liveliness token, receive only
      // its own velocity commands.
EOF
  for r in "${robots[@]}"; do _acl_robot_rules "$k" "$r" "$r"; done
  echo '      // Simulated robots (sim): any robot id sim-*, nothing else.'
  _acl_robot_rules "$k" sim 'sim-$*'
  cat <<EOF
      // Every robot: learn that its topics have subscribers (a client sends a publication only
      // after the router delivered a matching subscriber declaration, and the services
      // subscribe with wildcards), and watch the services' liveliness tokens.
EOF
  _acl_rule robots-see-subscribers egress declare_subscriber \
    "$k/robot/*/scan" "$k/robot/*/odom" "$k/robot/*/status" "$k/robot/*/goal" \
    "$k/robot/*/planner" "$k/robot/*/cancel"
  _acl_rule robots-watch-services ingress declare_liveliness_subscriber,liveliness_query \
    "$k/alive/service/**"
  _acl_rule robots-see-services egress liveliness_token "$k/alive/service/**"
  echo '      // Services: subscribe to what their stage reads, publish what it writes.'
  _acl_service_rules "$k" costmap "scan odom" costmap
  _acl_service_rules "$k" waypoint "goal cancel costmap odom" "waypoint goal_result"
  _acl_service_rules "$k" inference "costmap waypoint planner" cmd_vel
  echo '      // Pipeline workers: the three stages of a robot in one process; they share the'
  echo '      // robots by watching the liveliness tokens of the workers.'
  # (waypoint: the plan, sent only while an operator's view subscribes to it)
  _acl_service_rules "$k" worker "scan odom goal cancel planner" \
    "cmd_vel refusal goal_result waypoint"
  _acl_rule worker-watch-workers ingress declare_liveliness_subscriber,liveliness_query \
    "$k/alive/service/worker/*"
  _acl_rule worker-see-workers egress liveliness_token "$k/alive/service/worker/*"
  echo '      // Every service: serve robots that hold a liveliness token, answer health queries.'
  _acl_rule services-watch-robots ingress declare_liveliness_subscriber,liveliness_query \
    "$k/alive/robot/*"
  _acl_rule services-see-robots egress liveliness_token "$k/alive/robot/*"
  _acl_rule services-health-queries egress query "$k/service/*/*/health"
  echo '      // Health checkers (the services'"'"' own Docker healthchecks, ops): ask every service.'
  _acl_rule health-ask ingress query "$k/service/*/*/health"
  _acl_rule health-replies egress reply "$k/service/*/*/health"
  echo '      // ops: watch every robot topic and liveliness token, send and cancel goals.'
  _acl_rule ops-subscribe ingress declare_subscriber "$k/robot/**"
  _acl_rule ops-receive egress put "$k/robot/**"
  _acl_rule ops-goal ingress put "$k/robot/*/goal" "$k/robot/*/cancel"
  _acl_rule ops-see-goal-subscribers egress declare_subscriber "$k/robot/*/goal" "$k/robot/*/cancel"
  _acl_rule ops-watch ingress declare_liveliness_subscriber,liveliness_query "$k/alive/**"
  _acl_rule ops-see-tokens egress liveliness_token "$k/alive/**"
  echo '      // router: another router of the mesh relays everything of the deployment.'
  _acl_rule mesh ingress,egress put,delete,declare_subscriber,query,declare_queryable,reply,liveliness_token,declare_liveliness_subscriber,liveliness_query \
    "$k/**"
  cat <<EOF
    ],
    subjects: [
EOF
  for u in "${robots[@]}" sim "${ACL_SERVICES[@]}" ops router; do
    printf '      { id: "%s", %s: ["%s"] },\n' "$u" "$field" "$u"
  done
  printf '      { id: "robots", %s: %s },\n' "$field" "$(_acl_list "${robots[@]}" sim)"
  printf '      { id: "services", %s: %s },\n' "$field" "$(_acl_list "${ACL_SERVICES[@]}")"
  printf '      { id: "health", %s: %s },\n' "$field" "$(_acl_list "${ACL_SERVICES[@]}" ops)"
  cat <<EOF
    ],
    policies: [
EOF
  for r in "${robots[@]}" sim; do
    printf '      { id: "%s", subjects: ["%s"], rules: %s },\n' "$r" "$r" \
      "$(_acl_list "$r-publish" "$r-token" "$r-command-subscribe" "$r-command-receive")"
  done
  printf '      { id: "robots", subjects: ["robots"], rules: %s },\n' \
    "$(_acl_list robots-see-subscribers robots-watch-services robots-see-services)"
  local extra
  for s in "${ACL_SERVICES[@]}"; do
    extra=()
    [ "$s" != worker ] || extra=(worker-watch-workers worker-see-workers)
    printf '      { id: "%s", subjects: ["%s"], rules: %s },\n' "$s" "$s" \
      "$(_acl_list "$s-subscribe" "$s-receive" "$s-publish" "$s-see-subscribers" "$s-token" \
        "$s-health-queryable" "$s-health-answer" "${extra[@]}")"
  done
  printf '      { id: "services", subjects: ["services"], rules: %s },\n' \
    "$(_acl_list services-watch-robots services-see-robots services-health-queries)"
  printf '      { id: "health", subjects: ["health"], rules: %s },\n' \
    "$(_acl_list health-ask health-replies)"
  printf '      { id: "ops", subjects: ["ops"], rules: %s },\n' \
    "$(_acl_list ops-subscribe ops-receive ops-goal ops-see-goal-subscribers ops-watch ops-see-tokens)"
  printf '      { id: "router", subjects: ["router"], rules: ["mesh"] },\n'
  cat <<EOF
    ],
  },
EOF
}
