candidates:
  - name: gait1-servo
    observe: [servo]
  - name: gait1-scan
    observe: [scan]
  - name: gait2-servo
    set: ["gait.preset=gait2"]
    observe: [servo]
  - name: gait1-0.5Hz-servo
    set: ["gait.freq=0.5"]
    observe: [servo]
  - name: gait1-2Hz-servo
    set: ["gait.freq=2.0"]
    observe: [servo]
  - name: gait1-links
    observe: [links]
