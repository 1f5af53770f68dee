<?xml version="1.0" encoding="utf-8"?>
<!-- The Cornell box of cornell_box.xml under Mitsuba's path tracer: all the light the diffuse
     walls pass between them (the faces the light does not reach are lit now). Render with
     `jaxrt render scenes/mitsuba/cornell_box_path.xml` or `mitsuba scenes/mitsuba/cornell_box_path.xml`. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="256"/>
    <default name="height" value="256"/>

    <default name="max_depth" value="-1"/>
    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="39.3"/>
        <string name="fov_axis" value="y"/>
        <transform name="to_world">
            <lookat origin="0, 1, 3.9" target="0, 1, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <bsdf type="twosided" id="white">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.73, 0.71, 0.68"/>
        </bsdf>
    </bsdf>
    <bsdf type="twosided" id="red">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.63, 0.065, 0.05"/>
        </bsdf>
    </bsdf>
    <bsdf type="twosided" id="green">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.14, 0.45, 0.091"/>
        </bsdf>
    </bsdf>
    <bsdf type="diffuse" id="blue">
        <spectrum name="reflectance" value="0.3"/>
    </bsdf>

    <!-- floor, ceiling, back wall (2 x 2 x 2 box from y = 0 to 2) -->
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate y="2"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <translate y="1" z="-1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate x="-1" y="1"/>
        </transform>
        <ref id="red"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate x="1" y="1"/>
        </transform>
        <ref id="green"/>
    </shape>

    <!-- a tall block and a short one -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.3" y="0.6" z="0.3"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.35" y="0.6" z="-0.35"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate y="1" angle="-18"/>
            <translate x="0.4" y="0.3" z="0.3"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.4" y="0.85" z="0.3"/>
        <float name="radius" value="0.25"/>
        <ref id="blue"/>
    </shape>

    <!-- the light: a 0.5 x 0.4 rectangle just below the ceiling, facing down -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="0.25" y="0.2"/>
            <rotate x="1" angle="90"/>
            <translate y="1.99"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="17, 12, 4"/>
        </emitter>
    </shape>
</scene>
