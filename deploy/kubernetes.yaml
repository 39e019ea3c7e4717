# crashcast on Kubernetes: Redis (single node; use Redis Cluster for scale: every key carries
# a {cam:ID} hash tag), the API behind a Service, and workers that share cameras via leases.
apiVersion: apps/v1
kind: StatefulSet
metadata: {name: crashcast-redis}
spec:
  serviceName: crashcast-redis
  replicas: 1
  selector: {matchLabels: {app: crashcast-redis}}
  template:
    metadata: {labels: {app: crashcast-redis}}
    spec:
      containers:
        - name: redis
          image: redis:7
          args: ["--appendonly", "yes"]
          ports: [{containerPort: 6379}]
          volumeMounts: [{name: data, mountPath: /data}]
  volumeClaimTemplates:
    - metadata: {name: data}
      spec: {accessModes: [ReadWriteOnce], resources: {requests: {storage: 10Gi}}}
---
apiVersion: v1
kind: Service
metadata: {name: crashcast-redis}
spec:
  selector: {app: crashcast-redis}
  ports: [{port: 6379}]
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: crashcast-api}
spec:
  replicas: 2
  selector: {matchLabels: {app: crashcast-api}}
  template:
    metadata: {labels: {app: crashcast-api}}
    spec:
      containers:
        - name: api
          image: crashcast:latest
          args: ["api", "--host", "0.0.0.0", "--port", "8000"]
          env:
            - {name: CRASHCAST_REDIS_URL, value: "redis://crashcast-redis:6379/0"}
            - name: CRASHCAST_API_KEYS
              valueFrom: {secretKeyRef: {name: crashcast-keys, key: api-keys}}
          ports: [{containerPort: 8000}]
          readinessProbe: {httpGet: {path: /readyz, port: 8000}}
          livenessProbe: {httpGet: {path: /healthz, port: 8000}}
---
apiVersion: v1
kind: Service
metadata: {name: crashcast-api}
spec:
  selector: {app: crashcast-api}
  ports: [{port: 80, targetPort: 8000}]
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: crashcast-worker}
spec:
  replicas: 3
  selector: {matchLabels: {app: crashcast-worker}}
  template:
    metadata: {labels: {app: crashcast-worker}}
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: worker
          image: crashcast:latest
          args: ["worker"]
          env:
            - {name: CRASHCAST_REDIS_URL, value: "redis://crashcast-redis:6379/0"}
          resources: {requests: {cpu: "1", memory: 1Gi}}
