# The HTTP contract of the isomarch render service: the source of truth.
# tests/contract/test_openapi.py diffs it, operation by operation and schema by schema,
# against the schema the app builds from its routes; change this file with the code.
openapi: 3.1.0
info:
  title: isomarch
  description: Ray-traces implicit surfaces (metaballs around the vertices of a base mesh) with OpenCL
    and answers with OpenEXR frames. The scene document and its conventions are fixed by FIELD.md; every
    error has the one Error body.
  version: 0.1.0
paths:
  /v1/render:
    post:
      tags:
      - render
      summary: Render one frame of a scene to an OpenEXR file
      operationId: renderFrame
      requestBody:
        description: The scene document (application/json), or a multipart body with the scene document
          in part 'scene' and an OBJ or PLY file in part 'mesh' whose vertices replace mesh.vertices (faces
          are ignored).
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/Scene'
            examples:
              minimal:
                summary: FIELD.md's minimal document, small
                value:
                  mesh:
                    vertices:
                    - - -0.4
                      - 0
                      - 0
                    - - 0.4
                      - 0
                      - 0
                    radius: 0.7
                    strength: 1.0
                  field:
                    falloff: soft
                    threshold: 0.3
                    noise:
                      amplitude: 0.2
                      frequency: 3.0
                      octaves: 2
                  camera:
                    position:
                    - 0
                    - 0
                    - 4
                    look_at:
                    - 0
                    - 0
                    - 0
                    fov_y_deg: 40
                    width: 32
                    height: 24
                  render:
                    grid:
                      resolution: 24
                    channels:
                    - N
          multipart/form-data:
            schema:
              properties:
                scene:
                  $ref: '#/components/schemas/Scene'
                mesh:
                  type: string
                  format: binary
                  description: OBJ ('v x y z' lines) or PLY (ascii or binary) file
              type: object
              required:
              - scene
            encoding:
              scene:
                contentType: application/json
              mesh:
                contentType: application/octet-stream
        required: true
      responses:
        '200':
          description: 'The frame: an OpenEXR file (scanline, float32 channels R, G, B, A, Z and those
            asked for in render.channels). Render statistics are in the headers.'
          headers:
            ETag:
              description: content hash of the EXR file
              schema:
                type: string
            X-Isomarch-Stats:
              description: every render statistic, as one JSON object
              schema:
                type: string
            X-Isomarch-Queue-Seconds:
              description: time spent waiting for a device
              schema:
                type: number
            X-Isomarch-Encode-Seconds:
              description: time spent writing the EXR file
              schema:
                type: number
            X-Isomarch-Device:
              description: the OpenCL device that rendered the frame
              schema:
                type: string
            X-Isomarch-Method:
              description: '''grid'' or ''march'''
              schema:
                type: string
            X-Isomarch-Prep-Seconds:
              description: host and device preparation time
              schema:
                type: number
            X-Isomarch-Render-Seconds:
              description: time in the render kernels
              schema:
                type: number
            X-Isomarch-Total-Seconds:
              description: the renderer's whole time
              schema:
                type: number
            X-Isomarch-Corners-Evaluated:
              description: field evaluations at grid corners (0 for march)
              schema:
                type: integer
            X-Isomarch-Corners-Dense:
              description: corners a dense grid would have evaluated
              schema:
                type: integer
            X-Isomarch-Bricks-Kept:
              description: grid bricks the surface may cross
              schema:
                type: integer
            X-Isomarch-Kernel-Spec:
              description: the -D defines of the kernel variant used
              schema:
                type: string
          content:
            image/x-exr:
              schema:
                type: string
                format: binary
        '400':
          description: The body cannot be read (bad Content-Length, broken multipart).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The body, the scene part or the mesh file is over its size limit (field and limit
            name which).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: The Content-Type is neither application/json nor multipart/form-data.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The scene is invalid or over a limit: field names the offending field (e.g. camera.width),
            limit and setting the bound.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '503':
          description: Every device is busy and the queue is full (or the wait passed queue_timeout_s).
            Retry after the number of seconds in Retry-After. A full queue is answered as soon as the
            body is read, so this may come before a 422 for the same body.
          headers:
            Retry-After:
              description: seconds to wait before retrying
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '504':
          description: The render ran past its time budget (setting render_timeout_s; limit gives it)
            and was stopped between kernel launches. The service goes on serving; lower the image size
            or the quality, or use /v1/render/check to see the cost.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
  /v1/render/check:
    post:
      tags:
      - render
      summary: Validate a scene and report what rendering it would cost, without rendering
      operationId: checkRender
      requestBody:
        description: The scene document (application/json), or a multipart body with the scene document
          in part 'scene' and an OBJ or PLY file in part 'mesh' whose vertices replace mesh.vertices (faces
          are ignored).
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/Scene'
            examples:
              minimal:
                summary: FIELD.md's minimal document, small
                value:
                  mesh:
                    vertices:
                    - - -0.4
                      - 0
                      - 0
                    - - 0.4
                      - 0
                      - 0
                    radius: 0.7
                    strength: 1.0
                  field:
                    falloff: soft
                    threshold: 0.3
                    noise:
                      amplitude: 0.2
                      frequency: 3.0
                      octaves: 2
                  camera:
                    position:
                    - 0
                    - 0
                    - 4
                    look_at:
                    - 0
                    - 0
                    - 0
                    fov_y_deg: 40
                    width: 32
                    height: 24
                  render:
                    grid:
                      resolution: 24
                    channels:
                    - N
          multipart/form-data:
            schema:
              properties:
                scene:
                  $ref: '#/components/schemas/Scene'
                mesh:
                  type: string
                  format: binary
                  description: OBJ ('v x y z' lines) or PLY (ascii or binary) file
              type: object
              required:
              - scene
            encoding:
              scene:
                contentType: application/json
              mesh:
                contentType: application/octet-stream
        required: true
      responses:
        '200':
          description: The scene would be accepted; this is what rendering it costs.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RenderCheck'
        '400':
          description: The body cannot be read (bad Content-Length, broken multipart).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The body, the scene part or the mesh file is over its size limit (field and limit
            name which).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: The Content-Type is neither application/json nor multipart/form-data.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The scene is invalid or over a limit: field names the offending field (e.g. camera.width),
            limit and setting the bound.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
  /v1/health:
    get:
      tags:
      - service
      summary: Liveness, queue state and limits
      operationId: fetchHealth
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/devices:
    get:
      tags:
      - service
      summary: The OpenCL devices visible to the service, and which ones render
      operationId: listDevices
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/DeviceList'
        '401':
          description: The service has a token and the request lacks it.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
  /metrics:
    get:
      tags:
      - service
      summary: 'Prometheus metrics: requests, render times, queue depth, errors'
      operationId: fetchMetrics
      responses:
        '200':
          description: Prometheus text exposition format
          content:
            text/plain:
              schema:
                type: string
        '401':
          description: The service has a token and the request lacks it.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
components:
  schemas:
    Camera:
      additionalProperties: false
      description: Pinhole camera of FIELD.md section 5.
      properties:
        position:
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Position
          type: array
        look_at:
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Look At
          type: array
        up:
          default:
          - 0.0
          - 1.0
          - 0.0
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Up
          type: array
        fov_y_deg:
          exclusiveMaximum: 180
          exclusiveMinimum: 0
          title: Fov Y Deg
          type: number
        width:
          maximum: 65536
          minimum: 1
          title: Width
          type: integer
        height:
          maximum: 65536
          minimum: 1
          title: Height
          type: integer
        near:
          default: 0.0
          minimum: 0
          title: Near
          type: number
        far:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          title: Far
      required:
      - position
      - look_at
      - fov_y_deg
      - width
      - height
      title: Camera
      type: object
    Channel:
      description: Optional output channel groups (R, G, B, A, Z are always written).
      enum:
      - N
      - P
      - T
      - cost
      title: Channel
      type: string
    Device:
      properties:
        platform:
          type: string
          title: Platform
        device:
          type: string
          title: Device
        type:
          type: string
          title: Type
          description: OpenCL device type, e.g. 'CPU' or 'GPU'
        selected:
          type: boolean
          title: Selected
          description: whether a renderer of this service runs on it
      additionalProperties: false
      type: object
      required:
      - platform
      - device
      - type
      - selected
      title: Device
      description: One OpenCL device visible to the service.
    DeviceList:
      properties:
        devices:
          items:
            $ref: '#/components/schemas/Device'
          type: array
          title: Devices
      additionalProperties: false
      type: object
      required:
      - devices
      title: DeviceList
      description: The OpenCL devices visible to the service.
    Error:
      properties:
        code:
          type: string
          enum:
          - bad_request
          - validation_error
          - limit_exceeded
          - payload_too_large
          - unsupported_media_type
          - unauthorized
          - not_found
          - method_not_allowed
          - queue_full
          - render_timeout
          - render_failed
          - internal_error
          title: Code
          description: machine-readable error kind
        message:
          type: string
          title: Message
          description: what went wrong and, where possible, how to fix it
        field:
          anyOf:
          - type: string
          - type: 'null'
          title: Field
          description: the offending field (the first one, when there are several)
        limit:
          anyOf:
          - type: integer
          - type: number
          - type: string
          - type: 'null'
          title: Limit
          description: the limit exceeded
        setting:
          anyOf:
          - type: string
          - type: 'null'
          title: Setting
          description: the service setting that sets that limit, e.g. 'max_pixels'
        errors:
          items:
            $ref: '#/components/schemas/FieldError'
          type: array
          title: Errors
          description: every field error found (validation errors)
        request_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Request Id
          description: the X-Request-Id of the request
      additionalProperties: false
      type: object
      required:
      - code
      - message
      title: Error
      description: The body of every 4xx and 5xx response.
    Falloff:
      description: The kernel k(q) of FIELD.md section 2, with q = |p - v|^2 / R^2.
      enum:
      - linear
      - soft
      - wyvill
      - blinn
      - inverse_square
      title: Falloff
      type: string
    FieldError:
      properties:
        field:
          anyOf:
          - type: string
          - type: 'null'
          title: Field
          description: dotted path of the field in the scene document (pydantic's loc joined with '.',
            e.g. 'camera.width'); null for the document as a whole
        message:
          type: string
          title: Message
        type:
          type: string
          title: Type
          description: machine-readable kind, e.g. 'less_than_equal'
        limit:
          anyOf:
          - type: integer
          - type: number
          - type: string
          - type: 'null'
          title: Limit
          description: the bound that was violated, where there is one
      additionalProperties: false
      type: object
      required:
      - field
      - message
      - type
      title: FieldError
      description: One problem with one field of the request.
    FieldSpec:
      additionalProperties: false
      description: 'The density field: one falloff for all vertices, a threshold, optional noise.'
      properties:
        falloff:
          $ref: '#/components/schemas/Falloff'
        threshold:
          exclusiveMinimum: 0
          title: Threshold
          type: number
        sharpness:
          default: 4.0
          description: Blinn's b in exp(-b q); used by the blinn falloff only
          exclusiveMinimum: 0
          maximum: 1000000.0
          title: Sharpness
          type: number
        noise:
          anyOf:
          - $ref: '#/components/schemas/Noise'
          - type: 'null'
          default: null
      required:
      - falloff
      - threshold
      title: FieldSpec
      type: object
    GridSettings:
      additionalProperties: false
      description: Quality knobs of the grid method (the 2005 note's method).
      properties:
        resolution:
          default: 160
          description: cells along the longest axis of the surface's bounding box
          maximum: 4096
          minimum: 4
          title: Resolution
          type: integer
        substeps:
          default: 4
          description: samples of the trilinear interpolant per cell crossed
          maximum: 64
          minimum: 1
          title: Substeps
          type: integer
        front:
          default: octree
          description: 'how bricks are found: ''octree'' descends from the whole box through boxes whose
            bound on F straddles T (complete); ''vertex'' spreads from the bricks holding vertices while
            the bound reaches T (the 2005 note''s front; misses surfaces that rise between weak vertices
            once cells are small)'
          enum:
          - octree
          - vertex
          title: Front
          type: string
      title: GridSettings
      type: object
    Health:
      properties:
        status:
          type: string
          const: ok
          title: Status
        version:
          type: string
          title: Version
        queue:
          $ref: '#/components/schemas/QueueState'
        limits:
          $ref: '#/components/schemas/Limits'
        render_timeout_s:
          type: number
          title: Render Timeout S
      additionalProperties: false
      type: object
      required:
      - status
      - version
      - queue
      - limits
      - render_timeout_s
      title: Health
      description: Liveness and readiness of the service.
    Limits:
      properties:
        max_pixels:
          type: integer
          title: Max Pixels
        max_vertices:
          type: integer
          title: Max Vertices
        max_grid_cells:
          type: integer
          title: Max Grid Cells
        max_march_steps:
          type: integer
          title: Max March Steps
        max_mesh_file_bytes:
          type: integer
          title: Max Mesh File Bytes
        max_body_bytes:
          type: integer
          title: Max Body Bytes
        max_scene_bytes:
          type: integer
          title: Max Scene Bytes
      additionalProperties: false
      type: object
      required:
      - max_pixels
      - max_vertices
      - max_grid_cells
      - max_march_steps
      - max_mesh_file_bytes
      - max_body_bytes
      - max_scene_bytes
      title: Limits
      description: The limits this service enforces before a render is queued.
    MarchSettings:
      additionalProperties: false
      description: Quality knobs of the plain ray-marching baseline.
      properties:
        steps:
          default: 640
          description: fixed steps across the longest axis of the surface's bounding box (step = longest
            extent / steps)
          maximum: 65536
          minimum: 4
          title: Steps
          type: integer
      title: MarchSettings
      type: object
    Mesh:
      additionalProperties: false
      description: 'The base mesh: vertices with a support radius and a strength each (or one for all).'
      properties:
        vertices:
          description: vertex positions, world units
          items:
            maxItems: 3
            minItems: 3
            prefixItems:
            - type: number
            - type: number
            - type: number
            type: array
          minItems: 1
          title: Vertices
          type: array
        radius:
          anyOf:
          - minimum: 1.0e-15
            type: number
          - items:
              minimum: 1.0e-15
              type: number
            type: array
          description: support radius R >= 1e-15, one number or one per vertex
          title: Radius
        strength:
          anyOf:
          - type: number
          - items:
              type: number
            type: array
          default: 1.0
          description: strength s (any sign), one number or one per vertex
          title: Strength
      required:
      - vertices
      - radius
      title: Mesh
      type: object
    Noise:
      additionalProperties: false
      description: fBm of Perlin's improved noise multiplied into the density (FIELD.md section 3).
      properties:
        amplitude:
          maximum: 1000.0
          minimum: 0
          title: Amplitude
          type: number
        frequency:
          exclusiveMinimum: 0
          maximum: 1000000.0
          title: Frequency
          type: number
        octaves:
          default: 1
          maximum: 12
          minimum: 1
          title: Octaves
          type: integer
        lacunarity:
          default: 2.0
          exclusiveMinimum: 0
          maximum: 16
          title: Lacunarity
          type: number
        gain:
          default: 0.5
          maximum: 4
          minimum: 0
          title: Gain
          type: number
        offset:
          default:
          - 0.0
          - 0.0
          - 0.0
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Offset
          type: array
      required:
      - amplitude
      - frequency
      title: Noise
      type: object
    QueueState:
      properties:
        devices:
          type: integer
          title: Devices
          description: renderers, one render at a time each
        running:
          type: integer
          title: Running
        waiting:
          type: integer
          title: Waiting
        capacity:
          type: integer
          title: Capacity
          description: 'running plus waiting renders accepted; beyond it: 503'
      additionalProperties: false
      type: object
      required:
      - devices
      - running
      - waiting
      - capacity
      title: QueueState
      description: Renders on the devices and waiting for one.
    RenderCheck:
      properties:
        ok:
          type: boolean
          const: true
          title: Ok
          description: 'always true: a scene that a render would refuse gets that render''s error'
        method:
          type: string
          title: Method
          description: '''grid'' or ''march'''
        width:
          type: integer
          title: Width
        height:
          type: integer
          title: Height
        pixels:
          type: integer
          title: Pixels
        vertices:
          type: integer
          title: Vertices
        cells:
          anyOf:
          - type: integer
          - type: 'null'
          title: Cells
          description: dense grid cells (grid method); null for march
        grid_shape:
          anyOf:
          - items:
              type: integer
            type: array
          - type: 'null'
          title: Grid Shape
          description: cells along x, y, z; null for march
        memory_bytes_estimate:
          anyOf:
          - type: integer
          - type: 'null'
          title: Memory Bytes Estimate
          description: device memory the render needs
        kernel_spec:
          additionalProperties: true
          type: object
          title: Kernel Spec
          description: the compile-time facts that select the kernel variant for this scene
        channels:
          items:
            type: string
          type: array
          title: Channels
          description: EXR channels the frame would have
        limits:
          $ref: '#/components/schemas/Limits'
      additionalProperties: false
      type: object
      required:
      - ok
      - method
      - width
      - height
      - pixels
      - vertices
      - cells
      - grid_shape
      - memory_bytes_estimate
      - kernel_spec
      - channels
      - limits
      title: RenderCheck
      description: What a render of the scene would cost, without rendering it.
    RenderSettings:
      additionalProperties: false
      description: 'How to render: method, quality and output channels.'
      properties:
        method:
          default: grid
          enum:
          - grid
          - march
          title: Method
          type: string
        grid:
          $ref: '#/components/schemas/GridSettings'
          default:
            resolution: 160
            substeps: 4
            front: octree
        march:
          $ref: '#/components/schemas/MarchSettings'
          default:
            steps: 640
        bisect_iters:
          default: 10
          description: bisection steps on a bracketed sign change
          maximum: 60
          minimum: 0
          title: Bisect Iters
          type: integer
        refine_iters:
          default: 8
          description: 'grid method: regula-falsi steps on the true field F around the root found on the
            interpolant (0: keep the interpolant''s root)'
          maximum: 32
          minimum: 0
          title: Refine Iters
          type: integer
        tail_cutoff:
          default: 1.0e-09
          description: 'blinn and inverse_square: a vertex''s term is dropped where it is below tail_cutoff
            * threshold'
          exclusiveMinimum: 0
          maximum: 0.01
          title: Tail Cutoff
          type: number
        channels:
          items:
            $ref: '#/components/schemas/Channel'
          title: Channels
          type: array
        z_background:
          default: 10000000000.0
          description: Z written where A = 0 (finite, so no Inf reaches a file)
          title: Z Background
          type: number
      title: RenderSettings
      type: object
    Scene:
      additionalProperties: false
      description: 'A whole render request: mesh, field, camera and render settings.'
      properties:
        mesh:
          $ref: '#/components/schemas/Mesh'
        field:
          $ref: '#/components/schemas/FieldSpec'
        camera:
          $ref: '#/components/schemas/Camera'
        render:
          $ref: '#/components/schemas/RenderSettings'
          default:
            method: grid
            grid:
              front: octree
              resolution: 160
              substeps: 4
            march:
              steps: 640
            bisect_iters: 10
            refine_iters: 8
            tail_cutoff: 1.0e-09
            channels: []
            z_background: 10000000000.0
      required:
      - mesh
      - field
      - camera
      title: Scene
      type: object
  securitySchemes:
    bearerAuth:
      type: http
      description: the service's token, when it has one (setting 'token')
      scheme: bearer
