# Alerts for the grasp service (loaded by prometheus.yml; usable as-is in a
# PrometheusRule's `spec.groups`). Thresholds are starting points: tune the latency
# budget to what the pick cells tolerate.
groups:
  - name: suction-grasp
    rules:
      - alert: SuctionGraspDown
        expr: up{job="suction-grasp"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: /metrics not scraped for a minute"

      - alert: SuctionGraspNotReady
        expr: suction_grasp_ready == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: the default policy cannot answer (see /readyz)"

      - alert: SuctionGraspServerErrors
        expr: sum by (instance) (rate(suction_grasp_http_requests_total{status=~"5..", status!="503"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: answering 5xx other than 503"

      - alert: SuctionGraspShedding
        expr: |
          sum(rate(suction_grasp_rejected_requests_total{reason="overloaded"}[5m]))
            /
          sum(rate(suction_grasp_http_requests_total{route=~"/v1/predict|/predict"}[5m]))
            > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "more than 5 % of predict requests refused as overloaded: scale out (check the HPA's maxReplicas)"

      - alert: SuctionGraspSlowPredict
        expr: |
          histogram_quantile(0.99,
            sum by (le) (rate(suction_grasp_http_request_duration_seconds_bucket{route=~"/v1/predict|/predict"}[5m])))
            > 2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "p99 of predict above 2 s for 10 minutes"
